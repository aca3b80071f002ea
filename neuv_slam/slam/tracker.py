"""Tracking: the 6-DoF pose of a frame optimised against the frozen map and decoder."""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

import torch

from neuv_slam.config import LossConfig, TrackingConfig
from neuv_slam.geometry import backproject_pixels, invert_pose, pose_distance, retract_pose
from neuv_slam.render.sampling import RaySamples
from neuv_slam.slam.gauss_newton import lm_step, pose_generators, ray_pose_gradients
from neuv_slam.slam.model_odometry import model_start
from neuv_slam.slam.neural_map import NeuralMap, RayRender
from neuv_slam.slam.rays import FrameData, RayBatch, make_rays, sample_pixels
from neuv_slam.slam.sdf_align import align_to_sdf

__all__ = ["TrackResult", "Tracker", "motion_model", "predict_pose"]


@dataclass
class TrackResult:
    c2w: torch.Tensor  # (4, 4) camera-to-world, the lowest-loss pose seen
    loss: float  # its loss
    iters: int  # iterations run (early stop may end before cfg.iters)
    iter_ms: list[float] = field(default_factory=list)
    # Why the frame could not be tracked (then c2w is the predicted pose and the frame must not be
    # integrated), None when it was.
    skipped: str | None = None
    hits: float = 1.0  # fraction of the sampled rays that hit the map, at the best pose
    resid: float = 0.0  # median |rendered - observed| ray depth there, metres
    start: torch.Tensor | None = None  # (4, 4) the pose the optimisation started from
    retries: int = 0  # optimisations rerun from other starts (slam.guard)
    align_ms: float = 0.0  # the point-to-SDF stage's time (tracking.sdf_iters), milliseconds


class _Best:
    """The lowest-loss pose seen while tracking, with what the guard needs to judge it."""

    def __init__(self, c2w: torch.Tensor) -> None:
        self.c2w, self.loss, self.hits, self.resid = c2w, float("inf"), 0.0, None

    def offer(
        self,
        loss: float,
        c2w: torch.Tensor,
        rays: RayBatch,
        parts: dict,
        rr: RayRender,
        n_rays: int,
    ) -> bool:
        """Keep pose c2w (4, 4) if its loss is the lowest yet; returns whether it was kept."""
        if not loss < self.loss:
            return False
        self.loss, self.c2w = loss, c2w.detach().clone()
        self.hits = rr.kept.numel() / n_rays
        self.resid = parts.get("depth_resid_median")
        if self.resid is None:  # tracking.outlier_factor 0: not computed by ray_loss
            self.resid = (rr.out.depth.detach() - rays.t_gt[rr.kept]).abs().median()
        return True

    def result(self, iters: int, iter_ms: list[float], start: torch.Tensor) -> TrackResult:
        resid = 0.0 if self.resid is None else float(self.resid)
        return TrackResult(
            self.c2w, self.loss, iters, iter_ms, hits=self.hits, resid=resid, start=start
        )


def _stalled(best_losses: list[float], tol: float) -> bool:
    """Whether the last iteration's step was kept and lowered the best loss by less than tol of
    it: converged. A step undone (the best loss unchanged) says the damping was too low, not that
    the minimum is reached."""
    if tol <= 0 or len(best_losses) < 2:
        return False
    gain = best_losses[-2] - best_losses[-1]
    return 0 < gain < tol * best_losses[-2]


# The point-to-SDF stage (tracking.sdf_iters) uses points whose SDF is within this many
# truncations of zero (beyond, free space is flat at the truncation), and counts residuals beyond
# SDF_HUBER_M (about the sensor's depth noise at 1-2 m) linearly.
SDF_BAND = 0.8
SDF_HUBER_M = 0.01
# ... and its pose is kept only if at least this share of the guess's rays still hit the map.
SDF_MIN_HITS = 0.98


def _pose_gradients(
    loss: torch.Tensor, rays: RayBatch, rr: RayRender, c2w: torch.Tensor, pivot: float
) -> torch.Tensor:
    """d loss / d xi of each ray that hit the map, (R', 6), for the update
    retract_pose(c2w, xi, pivot): autograd to the rays' origins and directions, then
    slam.gauss_newton.ray_pose_gradients."""
    grad_o, grad_d = torch.autograd.grad(loss, [rays.rays_o, rays.rays_d])
    k = rr.kept
    dirs_cam = rays.rays_d.detach()[k] @ c2w[:3, :3]
    return ray_pose_gradients(grad_o[k], grad_d[k], dirs_cam, pose_generators(c2w, pivot))


def _reusable(
    drawn: tuple[RaySamples, torch.Tensor] | None, c2w: torch.Tensor, pivot: float, limit: float
) -> RaySamples | None:
    """The samples last drawn, (samples, the pose (4, 4) they were drawn at), if they may be moved
    to pose c2w (4, 4): within `limit` metres of where they were drawn (translation plus the
    rotation's sweep at the pivot depth), never with limit 0 (tracking.resample_m). None: draw
    anew."""
    if drawn is None or limit == 0:
        return None
    dt, dr = pose_distance(drawn[1], c2w)
    return drawn[0] if float(dt + dr * pivot) <= limit else None


def _score(loss: torch.Tensor, rr: RayRender) -> tuple[float, int]:
    """A pose's (tracking loss, rays hitting the map) from its render; the loss is inf where no
    ray hits or it is not finite."""
    hits = rr.kept.numel()
    ok = hits > 0 and bool(torch.isfinite(loss))
    return (float(loss.detach()) if ok else float("inf")), hits


def _first_rejected(
    accept: Callable[[float, int], bool] | None, loss: torch.Tensor, rr: RayRender
) -> bool:
    """Whether a solver's start fails `accept`(`_score` of its first render); None accepts all.
    The solver then returns None and the tracker starts again from another pose."""
    return accept is not None and not accept(*_score(loss, rr))


def motion_model(cfg: TrackingConfig) -> str:
    """tracking.motion with "auto" resolved: the paper's tracker starts from the last pose, Gauss-
    Newton from frame-to-frame odometry (and the last pose)."""
    if cfg.motion != "auto":
        return cfg.motion
    return "zero" if cfg.method == "paper" else "odometry"


def predict_pose(prev: torch.Tensor, prev2: torch.Tensor | None, motion: str) -> torch.Tensor:
    """Initial guesses (K, 4, 4) c2w for the next frame from the last one or two poses (4, 4).

    "zero": the last pose. "constant_velocity": the last motion repeated, then the last pose as a
    fallback; the tracker starts from whichever fits the frame better, so one bad motion estimate
    cannot be extrapolated into a divergence.
    """
    if motion == "constant_velocity" and prev2 is not None:
        return torch.stack([prev @ invert_pose(prev2) @ prev, prev])
    return prev.clone()[None]


class Tracker:
    """A camera-axes se(3) update of the initial pose (geometry.retract_pose) optimised against
    the frozen map: Levenberg-Marquardt (tracking.method: gauss_newton) or the paper's Adam.

    The rays are drawn once per frame among valid-depth pixels away from the border; each iteration
    drops the rays whose depth residual exceeds outlier_factor x the median residual (occlusions,
    moving objects and depth noise otherwise pull the pose), and the lowest-loss pose is kept.
    """

    def __init__(self, cfg: TrackingConfig, loss: LossConfig, seed: int) -> None:
        self.cfg = cfg
        self.loss_cfg = loss
        self.gen = torch.Generator().manual_seed(seed)

    def track(self, nmap: NeuralMap, frame: FrameData, c2w_init: torch.Tensor) -> TrackResult:
        """c2w_init: (4, 4) initial pose, or (K, 4, 4) candidates (predict_pose): the optimisation
        starts from the candidate with the lowest loss on the frame's rays (with
        tracking.model_start "always", that candidate or its frame-to-model alignment,
        `_model_start`), first aligned to the map's SDF where tracking.sdf_iters > 0
        (`_sdf_start`)."""
        cfg = self.cfg
        inits = c2w_init.detach().to(nmap.device, torch.float32).reshape(-1, 4, 4)
        # One pixel set for all iterations: the losses of different iterations are then comparable,
        # so "lowest loss" picks the best pose rather than the luckiest draw of rays.
        u, v = sample_pixels(frame.valid, cfg.rays, cfg.border, self.gen)
        with nmap.field.frozen():
            guess, score = inits[0], None
            if len(inits) > 1:
                scores = self._scores(nmap, frame, u, v, inits)
                best = min(range(len(scores)), key=lambda i: scores[i][0])
                guess, score = inits[best], scores[best]
            if cfg.model_start == "always":
                guess, score = self._model_start(nmap, frame, u, v, guess, score)
            # Rotate about the frame's median-depth point (see geometry.retract_pose).
            pivot = float(frame.depth[frame.valid].median())
            solve = self._adam if cfg.method == "paper" else self._gauss_newton
            res, align_ms = None, 0.0
            if cfg.sdf_iters > 0:
                t0 = time.perf_counter()
                aligned, accept = self._sdf_start(nmap, frame, u, v, guess, score)
                align_ms = (time.perf_counter() - t0) * 1000
                res = solve(nmap, frame, u, v, aligned, pivot, accept)
            if res is None:
                res = solve(nmap, frame, u, v, guess, pivot)
        if not torch.isfinite(res.c2w).all():
            raise RuntimeError(f"frame {frame.index}: tracking produced a non-finite pose")
        res.start = guess  # the guess it came from (slam.guard retries the others)
        res.align_ms = align_ms
        return res

    def _model_start(
        self,
        nmap: NeuralMap,
        frame: FrameData,
        u: torch.Tensor,
        v: torch.Tensor,
        guess: torch.Tensor,
        score: tuple[float, int] | None,
    ) -> tuple[torch.Tensor, tuple[float, int] | None]:
        """The guess (4, 4) or its frame-to-model alignment (slam.model_odometry), whichever has
        the lower tracking loss on pixels (u, v), with its `_scores`; score: the guess's, if
        known (and it stays unknown, None, when there is no alignment to compare with)."""
        aligned = model_start(nmap, frame, guess)
        if aligned is None:
            return guess, score
        poses = torch.stack([guess, aligned]) if score is None else aligned[None]
        scores = self._scores(nmap, frame, u, v, poses)
        scores = scores if score is None else [score, *scores]
        return (guess, scores[0]) if scores[0][0] <= scores[1][0] else (aligned, scores[1])

    def _sdf_start(
        self,
        nmap: NeuralMap,
        frame: FrameData,
        u: torch.Tensor,
        v: torch.Tensor,
        guess: torch.Tensor,
        score: tuple[float, int] | None,
    ) -> tuple[torch.Tensor, Callable[[float, int], bool]]:
        """The guess (4, 4) aligned to the map's SDF (slam.sdf_align, tracking.sdf_iters), and the
        rule that keeps it: (loss, hits) of the aligned pose on pixels (u, v) -> whether it lowers
        the tracking loss of the guess without losing rays off the map; score: the guess's
        `_scores`, if known. The alignment is cheap but unguarded, so the rendering loss has the
        last word; the hits count too, since a pose whose rays leave the map is scored on fewer,
        possibly easier, rays. The solver's first iteration renders the aligned pose anyway, so
        it applies the rule there (no render of its own)."""
        cfg, k = self.cfg, frame.intrinsics
        pu, pv = sample_pixels(frame.valid, cfg.sdf_points, 0, self.gen)
        pts = backproject_pixels(pu, pv, frame.depth[pv, pu], k.fx, k.fy, k.cx, k.cy)
        band = SDF_BAND * nmap.render_cfg.truncation
        aligned = align_to_sdf(
            nmap.hmv, nmap.field, pts, guess, cfg.sdf_iters, band, SDF_HUBER_M, cfg.early_stop
        )
        loss_g, hits_g = score or self._scores(nmap, frame, u, v, guess[None])[0]
        return aligned, lambda loss, hits: loss < loss_g and hits >= SDF_MIN_HITS * hits_g

    def _adam(
        self,
        nmap: NeuralMap,
        frame: FrameData,
        u: torch.Tensor,
        v: torch.Tensor,
        c2w0: torch.Tensor,
        pivot: float,
        accept: Callable[[float, int], bool] | None = None,
    ) -> TrackResult | None:
        """The paper's tracker: Adam on the twist from c2w0 (4, 4), the lowest-loss pose kept.
        accept: see `_first_rejected`."""
        cfg = self.cfg
        # Translation (metres) and rotation (radians) get their own rates: Adam's first steps are
        # ~lr in every coordinate, and a rotation step moves a point by lr x its distance from the
        # pivot.
        rho = torch.zeros(3, device=nmap.device, requires_grad=True)
        phi = torch.zeros(3, device=nmap.device, requires_grad=True)
        opt = torch.optim.Adam(
            [{"params": [rho], "lr": cfg.lr}, {"params": [phi], "lr": cfg.lr_rot}],
            betas=(cfg.beta1, 0.999),
        )
        best = _Best(c2w0.clone())
        iter_ms: list[float] = []
        it = 0
        for it in range(1, cfg.iters + 1):
            t0 = time.perf_counter()
            # Exponential decay to lr_final x lr: Adam's steps are ~lr in size whatever the
            # gradient, so a constant rate leaves the pose jittering at that scale.
            decay = cfg.lr_final ** ((it - 1) / max(cfg.iters - 1, 1))
            for group, lr in zip(opt.param_groups, (cfg.lr, cfg.lr_rot), strict=True):
                group["lr"] = lr * decay
            xi = torch.cat([rho, phi])
            c2w = retract_pose(c2w0, xi, pivot)
            rays = make_rays(frame, u, v, c2w)
            loss, parts, rr = nmap.ray_loss(rays, self.loss_cfg, outlier_factor=cfg.outlier_factor)
            if it == 1 and _first_rejected(accept, loss, rr):
                return None
            if rr.kept.numel() == 0:  # e.g. a covered lens: nothing to track against
                return TrackResult(c2w0, float("inf"), it, iter_ms, "no ray hits the map")
            best.offer(float(loss.detach()), c2w, rays, parts, rr, cfg.rays)
            if it == cfg.iters:  # no pose left to try: the step's gradient would go unused
                iter_ms.append((time.perf_counter() - t0) * 1000)
                break
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            iter_ms.append((time.perf_counter() - t0) * 1000)
            if (torch.cat([rho, phi]).detach() - xi.detach()).abs().max() < cfg.early_stop:
                break
        return best.result(it, iter_ms, c2w0)

    def _gauss_newton(
        self,
        nmap: NeuralMap,
        frame: FrameData,
        u: torch.Tensor,
        v: torch.Tensor,
        c2w0: torch.Tensor,
        pivot: float,
        accept: Callable[[float, int], bool] | None = None,
    ) -> TrackResult | None:
        """Levenberg-Marquardt from c2w0 (4, 4) (slam.gauss_newton): a step that raises the loss
        is undone and retried with more damping, one that lowers it relaxes the damping. The rays
        keep their samples, moved with the camera, until the pose is tracking.resample_m away
        from where they were drawn. accept: see `_first_rejected`."""
        cfg = self.cfg
        best = _Best(c2w0.clone())
        damping, step, c2w = cfg.damping, None, c2w0
        # The samples last drawn and the pose they were drawn at (tracking.resample_m).
        drawn: tuple[RaySamples, torch.Tensor] | None = None
        iter_ms: list[float] = []
        best_losses: list[float] = []  # after each iteration
        it = 0
        for it in range(1, cfg.iters + 1):
            t0 = time.perf_counter()
            rays = make_rays(frame, u, v, c2w)
            rays.rays_o = rays.rays_o.detach().clone().requires_grad_(True)
            rays.rays_d = rays.rays_d.detach().requires_grad_(True)
            moved = _reusable(drawn, c2w, pivot, cfg.resample_m)
            loss, parts, rr = nmap.ray_loss(
                rays,
                self.loss_cfg,
                outlier_factor=cfg.outlier_factor,
                per_ray=it < cfg.iters,  # the step needs it, and no step follows the last
                moved=moved,
            )
            if it == 1 and _first_rejected(accept, loss, rr):
                return None
            if moved is None:
                drawn = (rr.samples, c2w)
            if rr.kept.numel() == 0:
                return TrackResult(c2w0, float("inf"), it, iter_ms, "no ray hits the map")
            kept = best.offer(float(loss.detach()), c2w, rays, parts, rr, cfg.rays)
            if not kept and step is None:  # a non-finite loss at the start: nothing to step from
                break
            if it == cfg.iters:  # no pose left to try: the step's gradient would go unused
                iter_ms.append((time.perf_counter() - t0) * 1000)
                break
            if kept:
                step = (_pose_gradients(loss, rays, rr, c2w, pivot), parts["per_ray"])
                damping = max(damping / 3.0, 1e-7) if it > 1 else damping
            else:
                damping *= 4.0
            delta = lm_step(*step, damping)
            c2w = retract_pose(best.c2w, delta, pivot)
            iter_ms.append((time.perf_counter() - t0) * 1000)
            best_losses.append(best.loss)
            if delta.abs().max() < cfg.early_stop or _stalled(best_losses, cfg.stall_tol):
                break
        return best.result(it, iter_ms, c2w0)

    def _scores(
        self,
        nmap: NeuralMap,
        frame: FrameData,
        u: torch.Tensor,
        v: torch.Tensor,
        poses: torch.Tensor,
    ) -> list[tuple[float, int]]:
        """(tracking loss, rays hitting the map) of each pose of poses (K, 4, 4) on pixels
        (u, v); the loss is inf for poses whose rays miss the map."""
        scores = []
        with torch.no_grad():
            for c2w in poses:
                loss, _, rr = nmap.ray_loss(
                    make_rays(frame, u, v, c2w),
                    self.loss_cfg,
                    outlier_factor=self.cfg.outlier_factor,
                )
                scores.append(_score(loss, rr))
        return scores
