"""Tracking: the 6-DoF pose of a frame optimised against the frozen map and decoder."""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import torch

from neuv_slam.config import LossConfig, TrackingConfig
from neuv_slam.geometry import invert_pose, retract_pose
from neuv_slam.slam.neural_map import NeuralMap
from neuv_slam.slam.rays import FrameData, make_rays, sample_pixels

__all__ = ["TrackResult", "Tracker", "predict_pose"]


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
    """Adam on a camera-axes se(3) update of the initial pose (geometry.retract_pose), map frozen.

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
        starts from the candidate with the lowest loss on the frame's rays."""
        cfg = self.cfg
        inits = c2w_init.detach().to(nmap.device, torch.float32).reshape(-1, 4, 4)
        # Translation (metres) and rotation (radians) get their own rates: Adam's first steps are
        # ~lr in every coordinate, and a rotation step moves a point by lr x its distance from the
        # pivot.
        rho = torch.zeros(3, device=nmap.device, requires_grad=True)
        phi = torch.zeros(3, device=nmap.device, requires_grad=True)
        opt = torch.optim.Adam(
            [{"params": [rho], "lr": cfg.lr}, {"params": [phi], "lr": cfg.lr_rot}],
            betas=(cfg.beta1, 0.999),
        )
        best_loss, best, hits, resid = float("inf"), inits[0].clone(), 0.0, None
        iter_ms: list[float] = []
        it = 0
        # One pixel set for all iterations: the losses of different iterations are then comparable,
        # so "lowest loss" picks the best pose rather than the luckiest draw of rays.
        u, v = sample_pixels(frame.valid, cfg.rays, cfg.border, self.gen)
        with nmap.field.frozen():
            c2w0 = inits[0] if len(inits) == 1 else self._best_start(nmap, frame, u, v, inits)
            best = c2w0.clone()
            # Rotate about the frame's median-depth point (see geometry.retract_pose).
            pivot = float(frame.depth[frame.valid].median())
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
                loss, parts, rr = nmap.ray_loss(
                    rays, self.loss_cfg, outlier_factor=cfg.outlier_factor
                )
                if rr.kept.numel() == 0:  # e.g. a covered lens: nothing to track against
                    return TrackResult(c2w0, float("inf"), it, iter_ms, "no ray hits the map")
                value = float(loss.detach())
                if value < best_loss:
                    best_loss, best = value, c2w.detach().clone()
                    hits = rr.kept.numel() / cfg.rays
                    resid = parts.get("depth_resid_median")
                    if resid is None:  # tracking.outlier_factor 0: not computed by ray_loss
                        resid = (rr.out.depth.detach() - rays.t_gt[rr.kept]).abs().median()
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
                iter_ms.append((time.perf_counter() - t0) * 1000)
                if (torch.cat([rho, phi]).detach() - xi.detach()).abs().max() < cfg.early_stop:
                    break
        if not torch.isfinite(best).all():
            raise RuntimeError(f"frame {frame.index}: tracking produced a non-finite pose")
        resid = 0.0 if resid is None else float(resid)
        return TrackResult(best, best_loss, it, iter_ms, hits=hits, resid=resid, start=c2w0)

    def _best_start(
        self,
        nmap: NeuralMap,
        frame: FrameData,
        u: torch.Tensor,
        v: torch.Tensor,
        inits: torch.Tensor,
    ) -> torch.Tensor:
        """The candidate pose of inits (K, 4, 4) with the lowest loss on pixels (u, v); candidates
        whose rays miss the map count as worst."""
        losses = []
        with torch.no_grad():
            for c2w in inits:
                loss, _, rr = nmap.ray_loss(
                    make_rays(frame, u, v, c2w),
                    self.loss_cfg,
                    outlier_factor=self.cfg.outlier_factor,
                )
                ok = rr.kept.numel() > 0 and bool(torch.isfinite(loss))
                losses.append(float(loss) if ok else float("inf"))
        return inits[min(range(len(losses)), key=losses.__getitem__)]
