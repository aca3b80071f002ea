"""Mapping: grow hashMV from tracked frames and optimise the field over a window of keyframes."""

from __future__ import annotations

import dataclasses
import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch

from neuv_slam.config import LossConfig, MapConfig, MappingConfig
from neuv_slam.datasets.frame import Intrinsics
from neuv_slam.field.vdf import VoxelField
from neuv_slam.geometry import pixel_rays, retract_pose, retract_poses
from neuv_slam.slam.neural_map import NeuralMap
from neuv_slam.slam.rays import FrameData, RayBatch, concat_rays, draw_pixels, make_rays, pixel_pool
from neuv_slam.slam.row_adam import RowSparseAdam

__all__ = ["Keyframe", "Mapper", "field_optimizers", "refinement_lr_scale"]

log = logging.getLogger("neuv_slam")


@dataclass
class Keyframe:
    """A keyframe keeps a random subset of its valid pixels (as Co-SLAM), not the whole image.

    u, v: (P,) int64 pixel column/row; rgb: (P, 3); depth: (P,) z-depth metres; c2w: (4, 4), refined
    by mapping unless it is the first keyframe (which anchors the map's frame).
    """

    index: int
    c2w: torch.Tensor
    u: torch.Tensor
    v: torch.Tensor
    rgb: torch.Tensor
    depth: torch.Tensor
    intrinsics: Intrinsics

    def rays(self, pick: torch.Tensor, c2w: torch.Tensor) -> RayBatch:
        k = self.intrinsics
        u, v = self.u[pick], self.v[pick]
        o, d, z = pixel_rays(u, v, k.fx, k.fy, k.cx, k.cy, c2w)
        return RayBatch(o, d, self.depth[pick] / z, z, self.rgb[pick])

    def random_rays(self, n: int, c2w: torch.Tensor, gen: torch.Generator) -> RayBatch:
        """Rays through n of the kept pixels drawn with replacement (gen: a CPU generator)."""
        pick = torch.randint(self.u.numel(), (n,), generator=gen).to(c2w.device)
        return self.rays(pick, c2w)

    def to_state(self) -> dict:
        return {
            "index": self.index,
            "c2w": self.c2w,
            "u": self.u,
            "v": self.v,
            "rgb": self.rgb,
            "depth": self.depth,
            "intrinsics": dataclasses.asdict(self.intrinsics),
        }

    @classmethod
    def from_state(cls, state: dict) -> Keyframe:
        return cls(**{**state, "intrinsics": Intrinsics(**state["intrinsics"])})


def field_optimizers(field: VoxelField, cfg: MappingConfig) -> list[torch.optim.Optimizer]:
    """The mapper's optimisers of a field; the first holds ``sdf_raw`` and ``feat`` (it follows their
    growth). With sparse vertex gradients (``mapping.vertex_optimizer: sparse_adam``) the vertices get
    SparseAdam (slam.row_adam) and the decoder its own dense Adam."""
    vertices = [
        {"params": [field.sdf_raw], "lr": cfg.lr_field},
        {"params": [field.feat], "lr": cfg.lr_feature},
    ]
    decoder = {"params": list(field.decoder.parameters()), "lr": cfg.lr_decoder}
    if field.sparse_grad:
        return [RowSparseAdam(vertices), torch.optim.Adam([decoder])]
    return [torch.optim.Adam([*vertices, decoder])]


def refinement_lr_scale(it: int, iters: int) -> float:
    """Factor on the mapping rates at step `it` of `iters` of the global refinement: a half cosine
    from 1 to 0.01. Adam at a fixed rate keeps moving each parameter by about the rate, so a
    refinement that ends at full rate leaves the colour field jittering (Replica excerpt, 900 extra
    steps: 26.70 dB at a fixed rate, 26.82 dB decayed; docs/results.md, "Colour term of mapping")."""
    return max(0.5 * (1.0 + math.cos(math.pi * it / iters)), 0.01)


def _set_rates(opts: list[torch.optim.Optimizer], base: list[list[float]], scale: float) -> None:
    """Every param group's rate to its base rate (one list per optimiser) times scale."""
    for opt, lrs in zip(opts, base, strict=True):
        for group, lr in zip(opt.param_groups, lrs, strict=True):
            group["lr"] = lr * scale


def _paused_state(paused: dict | None) -> dict | None:
    """A paused refinement as tensors and plain containers (for the checkpoint)."""
    if paused is None:
        return None
    opt = paused["pose_opt"]
    return {
        "iters": paused["iters"],
        "done": paused["done"],
        "xis": [xi.detach().clone() for xi in paused["xis"]],
        "pose_opt": None if opt is None else opt.state_dict(),
    }


def _load_paused(state: dict | None, device: torch.device, cfg: MappingConfig) -> dict | None:
    if state is None:
        return None
    xis = [xi.to(device).requires_grad_(True) for xi in state["xis"]]
    opt = torch.optim.Adam(xis, lr=cfg.lr_pose) if xis else None
    if opt is not None:
        opt.load_state_dict(state["pose_opt"])
    return {"iters": state["iters"], "done": state["done"], "xis": xis, "pose_opt": opt}


class Mapper:
    """Owns the field optimiser and the keyframe set.

    Keyframe policy. ``interval``: every ``keyframe_interval`` mapped frames. ``overlap`` (default): a
    frame becomes a keyframe when less than ``keyframe_overlap`` of its observed points lay inside the
    map before it was integrated (it saw new space), or ``keyframe_interval`` frames have passed (so
    revisited areas are still refreshed). The window of each mapping step is the current frame, the
    latest keyframe and ``window - 1`` keyframes drawn at random (Vox-Fusion's choice), which keeps old
    areas from being forgotten.
    """

    def __init__(
        self,
        nmap: NeuralMap,
        cfg: MappingConfig,
        map_cfg: MapConfig,
        loss: LossConfig,
        seed: int,
    ) -> None:
        self.nmap = nmap
        self.cfg = cfg
        self.map_cfg = map_cfg
        self.loss_cfg = loss
        self.gen = torch.Generator().manual_seed(seed + 1)
        self.keyframes: list[Keyframe] = []
        self.frames_since_kf = 0
        self.mapped_frames: int | None = 0  # None: a checkpoint from before it was counted
        self.iter_ms: list[float] = []
        self.optimizers = field_optimizers(self.nmap.field, self.cfg)
        self._paused: dict | None = None  # a refinement stopped midway (refine_keyframes)
        self._changed: list[torch.Tensor | None] | None = None  # record_changes

    def _new_keyframe(self, frame: FrameData, c2w: torch.Tensor, pool: torch.Tensor) -> Keyframe:
        """The frame as a keyframe at pose c2w (4, 4), its pixels drawn from its pixel_pool."""
        h, w = frame.depth.shape
        n = max(1, int(self.cfg.keyframe_pixel_fraction * h * w))
        u, v = draw_pixels(pool, w, n, self.gen)
        return Keyframe(
            frame.index,
            c2w.detach().clone(),
            u,
            v,
            frame.rgb[v, u],
            frame.depth[v, u],
            frame.intrinsics,
        )

    def _integrate(self, frame: FrameData, c2w: torch.Tensor, first: bool) -> float | None:
        """Grow the map by the frame's observed points; returns the fraction of them that lay inside
        the map before (0 for the first frame), or None, the map unchanged, when that needs more
        than map.max_new_voxels new voxels. The field grows with the vertex optimiser, which
        carries its state over (field.storage)."""
        points, is_edge = self.nmap.observed_points(frame, c2w, self.map_cfg.point_stride)
        coverage = 0.0 if first else self.nmap.coverage(points)
        res = self.nmap.allocate(points, is_edge, c2w, limit=self.map_cfg.max_new_voxels)
        if isinstance(res, int):
            log.warning(
                "frame %d not integrated nor mapped: it would allocate %d new voxels, more than "
                "map.max_new_voxels = %d (a wrong pose, or depth far beyond the scene?)",
                frame.index,
                res,
                self.map_cfg.max_new_voxels,
            )
            return None
        self.nmap.field.ensure_capacity(self.nmap.hmv.num_vertices, self.optimizers[0])
        self.nmap.init_vertices(res.new_vertices, frame, c2w)
        return coverage

    def _window(self) -> list[int]:
        n = len(self.keyframes)
        if n == 0:
            return []
        others = torch.randperm(max(n - 1, 1), generator=self.gen)[: self.cfg.window - 1].tolist()
        return sorted({n - 1, *[i for i in others if i < n - 1]})

    def step(self, frame: FrameData, c2w: torch.Tensor) -> torch.Tensor:
        """Integrate a tracked frame and run one mapping step. Returns its (refined) pose (4, 4)."""
        first = not self.keyframes
        c2w = c2w.detach().to(self.nmap.device, torch.float32)
        coverage = self._integrate(frame, c2w, first)
        if coverage is None:
            return c2w
        if self.mapped_frames is not None:
            self.mapped_frames += 1
        window = self._window()
        refine = self.cfg.refine_poses and not first
        xi_cur = torch.zeros(6, device=c2w.device, requires_grad=refine)
        xis = {i: torch.zeros(6, device=c2w.device, requires_grad=True) for i in window if i > 0}
        pose_params = ([xi_cur] if refine else []) + (list(xis.values()) if refine else [])
        pose_opt = torch.optim.Adam(pose_params, lr=self.cfg.lr_pose) if pose_params else None

        iters = self.cfg.first_iters if first else self.cfg.iters
        n_frames = 1 + len(window)
        per = max(1, self.cfg.rays // n_frames)
        pool, width = pixel_pool(frame.valid, 0), frame.valid.shape[1]
        kfs = [self.keyframes[i] for i in window]
        twists = [xi_cur, *(xis.get(i) for i in window)] if refine else [None] * (1 + len(kfs))
        for _ in range(iters):
            t0 = time.perf_counter()
            u, v = draw_pixels(pool, width, self.cfg.rays - per * len(window), self.gen)
            pose, *poses = retract_poses([c2w, *(kf.c2w for kf in kfs)], twists)
            batches = [make_rays(frame, u, v, pose)]
            batches += [kf.random_rays(per, p, self.gen) for kf, p in zip(kfs, poses, strict=True)]
            self._iterate(batches, pose_opt, t0)

        with torch.no_grad():
            for i, xi in xis.items():
                if refine:
                    self.keyframes[i].c2w = retract_pose(self.keyframes[i].c2w, xi)
            c2w = retract_pose(c2w, xi_cur.detach())
        self.frames_since_kf += 1
        if first or self._is_keyframe(coverage):
            self.keyframes.append(self._new_keyframe(frame, c2w, pool))
            self.frames_since_kf = 0
        return c2w

    def _iterate(
        self, batches: list[RayBatch], pose_opt: torch.optim.Optimizer | None, t0: float
    ) -> None:
        """One optimiser step of the field (and the poses) on the rays; t0: its perf_counter start."""
        loss, _, _ = self.nmap.ray_loss(
            concat_rays(batches), self.loss_cfg, jitter=self.gen, color_norm=self.cfg.color_loss
        )
        for opt in self.optimizers:
            opt.zero_grad(set_to_none=True)
        if pose_opt is not None:
            pose_opt.zero_grad(set_to_none=True)
        loss.backward()
        if self._changed is not None:
            self._changed.append(self._rows_with_gradients())
        for opt in self.optimizers:
            opt.step()
        if pose_opt is not None:
            pose_opt.step()
        self.iter_ms.append((time.perf_counter() - t0) * 1000)

    def _rows_with_gradients(self) -> torch.Tensor | None:
        """Vertex rows (K,) int64 the vertex optimiser's next step may change: those in the sparse
        gradients (SparseAdam leaves the others as they are); None with dense gradients (all)."""
        field = self.nmap.field
        rows = []
        for p in (field.sdf_raw, field.feat):
            if p.grad is None:
                continue
            if not p.grad.is_sparse:
                return None
            rows.append(p.grad._indices()[0])
        return (
            torch.cat(rows) if rows else torch.zeros(0, dtype=torch.int64, device=self.nmap.device)
        )

    def record_changes(self) -> None:
        """From now on remember which vertex rows the optimiser changes (changed_rows)."""
        self._changed = []

    def changed_rows(self) -> torch.Tensor | None:
        """(K,) int64 sorted vertex rows the optimiser changed since the last call (or since
        record_changes), None when it may have changed every row (dense gradients:
        mapping.vertex_optimizer adam). What the two-process mode sends of the field."""
        rows, self._changed = self._changed, []
        if rows is None or any(r is None for r in rows):
            return None
        if not rows:
            return torch.zeros(0, dtype=torch.int64, device=self.nmap.device)
        return torch.unique(torch.cat(rows))

    def refine_keyframes(self, iters: int, stop: Callable[[], bool] = lambda: False) -> bool:
        """Global refinement after the last frame: `iters` steps of the field and of every keyframe
        pose but the first, each on `mapping.rays` rays spread evenly over all keyframes.

        During the run a keyframe is optimised only when it falls in a window; this pass fits the
        whole map to all of them at once, before the mesh is extracted. The trajectory keeps the
        poses the frames were given online. The rates follow `refinement_lr_scale`; the optimisers
        get their own rates back afterwards.

        stop() is asked before every step: when it says so the refinement pauses, its progress
        (step, pose updates, their optimiser) kept in `state_dict`, and returns False; called again
        (after a resume) it continues where it paused, to the same end. Returns True once done.
        """
        if iters <= 0 or not self.keyframes:
            return True
        xis, pose_opt, start = self._refinement(iters)
        per = max(1, self.cfg.rays // len(self.keyframes))
        kfs = self.keyframes
        twists = [None, *xis] if xis else [None] * len(kfs)
        opts = [*self.optimizers, *([pose_opt] if pose_opt is not None else [])]
        base_lr = [[g["lr"] for g in opt.param_groups] for opt in opts]
        try:
            for it in range(start, iters):
                if stop():
                    self._paused = {"iters": iters, "done": it, "xis": xis, "pose_opt": pose_opt}
                    return False
                t0 = time.perf_counter()
                _set_rates(opts, base_lr, refinement_lr_scale(it, iters))
                poses = retract_poses([kf.c2w for kf in kfs], twists)
                batches = [
                    kf.random_rays(per, p, self.gen) for kf, p in zip(kfs, poses, strict=True)
                ]
                self._iterate(batches, pose_opt, t0)
        finally:  # an interrupted refinement must not leave decayed rates in the checkpoint
            _set_rates(opts, base_lr, 1.0)
        self._paused = None
        with torch.no_grad():
            for kf, xi in zip(self.keyframes[1:], xis, strict=False):
                kf.c2w = retract_pose(kf.c2w, xi)
        return True

    def refinement_steps(self) -> int:
        """The global refinement's length: `mapping.final_iters` at most, no more than draw each
        kept keyframe pixel `mapping.final_visits` times on average (each step draws
        `mapping.rays` rays over all keyframes), and no more than `mapping.final_share` x
        `mapping.iters` per mapped frame (README, "Configs"; a 3-frame run gets 45 steps)."""
        steps = self.cfg.final_iters
        if self.cfg.final_visits > 0:
            kept = sum(kf.u.numel() for kf in self.keyframes)
            steps = min(steps, math.ceil(self.cfg.final_visits * kept / self.cfg.rays))
        if self.cfg.final_share > 0 and self.mapped_frames is not None:
            steps = min(
                steps, math.ceil(self.cfg.final_share * self.cfg.iters * self.mapped_frames)
            )
        return steps

    def _refinement(self, iters: int) -> tuple[list[torch.Tensor], torch.optim.Adam | None, int]:
        """Pose updates, their optimiser and the first step: fresh, or those of a paused
        refinement of the same length."""
        paused = self._paused
        if paused is not None and paused["iters"] == iters:
            return paused["xis"], paused["pose_opt"], paused["done"]
        device = self.nmap.device
        n_posed = len(self.keyframes) - 1 if self.cfg.refine_poses else 0
        xis = [torch.zeros(6, device=device, requires_grad=True) for _ in range(n_posed)]
        pose_opt = torch.optim.Adam(xis, lr=self.cfg.lr_pose) if xis else None
        return xis, pose_opt, 0

    def _is_keyframe(self, coverage: float) -> bool:
        if self.frames_since_kf >= self.cfg.keyframe_interval:
            return True
        return self.cfg.keyframe_policy == "overlap" and coverage < self.cfg.keyframe_overlap

    def keyframe_poses(self) -> dict[int, np.ndarray]:
        """{frame index: (4, 4) float64 c2w} of the keyframes, as mapping has refined them."""
        return {kf.index: kf.c2w.detach().cpu().double().numpy() for kf in self.keyframes}

    def state_dict(self) -> dict:
        return {
            "keyframes": [kf.to_state() for kf in self.keyframes],
            "frames_since_kf": self.frames_since_kf,
            "mapped_frames": self.mapped_frames,
            "optimizers": [opt.state_dict() for opt in self.optimizers],
            "gen": self.gen.get_state(),
            "iter_ms": list(self.iter_ms),
            "paused_refinement": _paused_state(self._paused),
        }

    def load_state_dict(self, state: dict) -> None:
        self.keyframes = [Keyframe.from_state(kf) for kf in state["keyframes"]]
        self.frames_since_kf = state["frames_since_kf"]
        self.mapped_frames = state.get("mapped_frames")
        self.optimizers = field_optimizers(self.nmap.field, self.cfg)
        # Checkpoints written before mapping.vertex_optimizer hold the one dense Adam as "optimizer".
        saved_opts = state["optimizers"] if "optimizers" in state else [state["optimizer"]]
        if len(saved_opts) != len(self.optimizers):
            # One optimiser is dense Adam over vertices and decoder; sparse_adam adds the decoder's.
            written = "adam" if len(saved_opts) == 1 else "sparse_adam"
            raise ValueError(
                f"Mapper.load_state_dict: the checkpoint holds {len(saved_opts)} field "
                f"optimiser(s), this config builds {len(self.optimizers)}: it was written with "
                f"mapping.vertex_optimizer={written} (the default until 2026-12-15 was adam); resume "
                f"with --set mapping.vertex_optimizer={written}"
            )
        for opt, saved in zip(self.optimizers, saved_opts, strict=True):
            opt.load_state_dict(saved)
        self.gen.set_state(state["gen"])
        self.iter_ms = list(state["iter_ms"])
        self._paused = _load_paused(state.get("paused_refinement"), self.nmap.device, self.cfg)
