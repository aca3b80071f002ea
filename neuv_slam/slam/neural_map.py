"""The NeuV-SLAM scene model: the hashMV structure plus the VDF field, rendered along rays.

This is the state the tracker (frozen) and the mapper (optimised) share. It owns no optimiser and
reads no config beyond the sections handed to it.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import torch

from neuv_slam.config import Config, LossConfig, RenderConfig
from neuv_slam.field.vdf import VoxelField, sdf_from_depth
from neuv_slam.geometry import pixel_rays
from neuv_slam.map.allocation import frame_points
from neuv_slam.map.hashmv import AllocResult, HashMV
from neuv_slam.render.losses import LossWeights, ray_losses, total_loss
from neuv_slam.render.raycast import clip_to_box
from neuv_slam.render.sampling import PackedSamples, RaySamples, relocate_samples, sample_rays
from neuv_slam.render.volume import RenderOut, render_samples
from neuv_slam.slam.rays import FrameData, RayBatch

__all__ = ["NeuralMap", "RayRender"]

# The field's generator is seeded with seed + this; the tracker's with seed, the mapper's seed + 1.
FIELD_SEED_OFFSET = 2
# Training rays end this many truncations behind their observed depth: just past the truncation
# band behind the surface, which the SDF loss and the rendering weights need.
FAR_TRUNCATIONS = 2.0
# Metres: the outlier test's median residual is at least this, so that a batch fitting almost
# perfectly does not drop every ray with a millimetre of error.
OUTLIER_FLOOR_M = 1e-3
# render_image enlarges the map's box by this fraction of the voxel edge, far above float rounding of
# the ray depths, so that a cut never falls inside a voxel.
BOX_MARGIN = 1e-2


@dataclass
class RayRender:
    """What one render of a ray batch gives: the compositing result, the samples and their SDF.

    kept: (R',) indices of the input rays that hit the map; sdf: (N,) metres at the N valid samples,
    packed; packed: those samples as flat lists (render.sampling.packed_samples).
    """

    out: RenderOut
    samples: RaySamples
    sdf: torch.Tensor
    kept: torch.Tensor
    packed: PackedSamples


class NeuralMap:
    """hashMV + VDF, with the render settings they are rendered with."""

    def __init__(self, hmv: HashMV, field: VoxelField, render: RenderConfig, sdf_init: str) -> None:
        self.hmv = hmv
        self.field = field
        self.render_cfg = render
        self.sdf_init = sdf_init

    @classmethod
    def build(cls, cfg: Config, device: torch.device | str) -> NeuralMap:
        hmv = HashMV(
            voxel_size=cfg.map.voxel_size,
            multires=cfg.map.multires,
            device=device,
            initial_capacity=cfg.map.initial_capacity,
        )
        field = VoxelField(
            feature_dim=cfg.field.feature_dim,
            hidden=cfg.field.decoder_hidden,
            layers=cfg.field.decoder_layers,
            activation=cfg.field.sdf_activation,
            initial_capacity=cfg.map.initial_capacity,
            device=device,
            sparse_grad=cfg.mapping.vertex_optimizer == "sparse_adam",
            generator=torch.Generator().manual_seed(cfg.seed + FIELD_SEED_OFFSET),
        )
        return cls(hmv, field, cfg.render, cfg.field.sdf_init)

    @property
    def device(self) -> torch.device:
        return self.field.sdf_raw.device

    # -- growth -------------------------------------------------------------------------------------

    def observed_points(
        self, frame: FrameData, c2w: torch.Tensor, point_stride: int
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The frame's valid depth back-projected at pose c2w (4, 4), every `point_stride`-th pixel:
        points (P, 3) world metres and is_edge (P,) bool (Canny edge pixels)."""
        if frame.edge is None:
            raise ValueError(
                f"frame {frame.index}: made without its edges (to_device(edges=False))"
            )
        k = frame.intrinsics
        return frame_points(
            frame.depth, frame.edge, k.fx, k.fy, k.cx, k.cy, c2w.detach(), point_stride
        )

    def allocate(
        self, points: torch.Tensor, is_edge: torch.Tensor, c2w: torch.Tensor, limit: int = 0
    ) -> AllocResult | int:
        """Allocate voxels for observed points (P, 3) seen from pose c2w (4, 4), edge points first
        (HashMV.allocate), with the truncation band around each (see `_band_points`); nothing,
        and the count instead, if that needs more than `limit` > 0 new voxels.

        The field is not grown here: whoever owns its optimiser grows it with
        `field.ensure_capacity(hmv.num_vertices, optimizer)`, then calls `init_vertices`.
        """
        return self.hmv.allocate(*self._band_points(points, is_edge, c2w.detach()), limit=limit)

    def init_vertices(
        self, new_vertices: torch.Tensor, frame: FrameData, c2w: torch.Tensor
    ) -> None:
        """Initial SDF of newly allocated vertices (N,) int64: from the frame's depth at pose c2w
        (4, 4) with `field.sdf_init: depth`, else left at zero."""
        if self.sdf_init != "depth" or new_vertices.numel() == 0:
            return
        k = frame.intrinsics
        xyz = self.hmv.vertex_positions(new_vertices)
        s = sdf_from_depth(
            xyz, frame.depth, k.fx, k.fy, k.cx, k.cy, c2w.detach(), self.render_cfg.truncation
        )
        self.field.set_sdf(new_vertices, s)

    def _band_points(
        self, points: torch.Tensor, is_edge: torch.Tensor, c2w: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Each observed point plus the points one truncation in front of and behind it on its ray.

        Rendering needs samples on both sides of the surface (the weight is a bell around the zero
        crossing); allocating only the voxel that holds the surface point leaves the far side empty
        whenever the surface lies near a voxel face, and biases rendered depth towards the camera.
        """
        centre = c2w[:3, 3]
        ray = points - centre
        step = ray * (self.render_cfg.truncation / ray.norm(dim=1, keepdim=True).clamp_min(1e-6))
        return (
            torch.cat([points, points - step, points + step]),
            torch.cat([is_edge, is_edge, is_edge]),
        )

    def coverage(self, points: torch.Tensor) -> float:
        """Fraction of points (P, 3) world metres already inside allocated voxels."""
        if points.shape[0] == 0:
            return 0.0
        level, _ = self.hmv.locate(points)
        return float((level >= 0).float().mean())

    # -- rendering ----------------------------------------------------------------------------------

    def render(
        self,
        rays_o: torch.Tensor,
        rays_d: torch.Tensor,
        far: torch.Tensor,
        jitter: torch.Generator | None = None,
        near: torch.Tensor | None = None,
        moved: RaySamples | None = None,
    ) -> RayRender:
        """Render rays: rays_o, rays_d (R, 3) world, unit; near, far: (R,) metres along the ray
        (near defaults to the camera).

        Sampling runs without gradients; the field and the compositing are
        render.volume.render_samples, through which gradients reach the field and the pose.
        moved: the samples of this very batch of pixels at another pose, to be moved with the rays
        (render.sampling.relocate_samples) instead of drawn anew; near, far and jitter are then
        those samples'.
        """
        cfg = self.render_cfg
        near = torch.zeros_like(far) if near is None else near
        with torch.no_grad():
            if moved is not None:
                samples = relocate_samples(self.hmv, moved, rays_o, rays_d)
            else:
                samples = sample_rays(
                    self.hmv,
                    rays_o.detach(),
                    rays_d.detach(),
                    near,
                    far,
                    step_size=cfg.step_size,
                    max_samples=cfg.max_samples,
                    jitter=jitter,
                )
        band = cfg.surface_band * cfg.truncation if cfg.surface_band > 0 else None
        sharp = cfg.sharpness if cfg.sharpness > 0 else cfg.truncation
        out, sdf, packed = render_samples(
            self.hmv, self.field, samples, rays_o, rays_d, sharp, band
        )
        return RayRender(out, samples, sdf, samples.ray_index, packed)

    def train_far(self, t_gt: torch.Tensor) -> torch.Tensor:
        """Far bound of rays with observed distance t_gt (R,): just past the truncation band behind it."""
        return t_gt + FAR_TRUNCATIONS * self.render_cfg.truncation

    def train_near(self, t_gt: torch.Tensor) -> torch.Tensor:
        """Near bound of rays with observed distance t_gt (R,): the camera, or `render.near_margin`
        metres in front of the observation (fewer free-space samples; faster, less carving)."""
        margin = self.render_cfg.near_margin
        return (t_gt - margin).clamp_min(0.0) if margin > 0 else torch.zeros_like(t_gt)

    def ray_loss(
        self,
        rays: RayBatch,
        loss_cfg: LossConfig,
        jitter: torch.Generator | None = None,
        outlier_factor: float = 0.0,
        color_norm: str = "l1",
        per_ray: bool = False,
        moved: RaySamples | None = None,
    ) -> tuple[torch.Tensor, dict, RayRender]:
        """The rendering loss of a ray batch (all rays must have valid observed depth).

        outlier_factor > 0 drops rays whose depth residual exceeds that many times the median
        residual of the batch (occlusions, moving objects and depth noise would otherwise dominate).
        color_norm: the colour term, "l1" (tracking) or "mse" (mapping.color_loss).
        Returns the scalar loss, its parts (with outlier_factor > 0 also "depth_resid_median", the
        median |rendered - observed| ray depth of the rays that hit the map; with per_ray also
        "per_ray", each kept ray's share of the loss (render.losses.ray_losses), (R',) detached)
        and the render. Rays that hit no voxel do not contribute. moved: see `render`.
        """
        far, near = self.train_far(rays.t_gt), self.train_near(rays.t_gt)
        rr = self.render(rays.rays_o, rays.rays_d, far, jitter, near, moved)
        k = rr.kept
        t_gt = rays.t_gt.index_select(0, k)
        mask = torch.ones_like(t_gt, dtype=torch.bool)
        resid_median = None
        if outlier_factor > 0 and k.numel() > 0:
            resid = (rr.out.depth.detach() - t_gt).abs()
            resid_median = resid.median()
            mask = resid <= outlier_factor * resid_median.clamp_min(OUTLIER_FLOOR_M)
        args = (
            rr.out,
            rr.sdf,
            rr.packed.t,
            rr.packed.ray,
            rays.rgb_gt.index_select(0, k),
            t_gt,
            self.render_cfg.truncation,
            LossWeights(**dataclasses.asdict(loss_cfg), color_norm=color_norm),
        )
        loss, parts = total_loss(*args, mask=mask)
        if per_ray:
            with torch.no_grad():
                parts["per_ray"] = ray_losses(*args, mask=mask)
        if resid_median is not None:
            parts["depth_resid_median"] = resid_median  # metres along the ray, before the mask
        return loss, parts, rr

    @torch.no_grad()
    def render_image(
        self,
        c2w: torch.Tensor,
        intrinsics,
        chunk: int = 2048,
        max_depth: float | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Render a full view: c2w (4, 4). Returns rgb (H, W, 3) in [0, 1] and z-depth (H, W) metres
        (0 where the ray hit no voxel). chunk: rays rendered at once; 2048 (some 90k samples) renders
        a view 1.17x faster on CPU than 8192, whose larger temporaries glibc maps afresh each time.

        Rays are first cut to the map's bounding box, slightly enlarged: the cut parts hold no
        voxel, so the samples, and the image, are those of the uncut rays; only the lattice
        traversal of empty space beyond the map is saved."""
        k = intrinsics
        far_value = self.render_cfg.max_depth if max_depth is None else max_depth
        c2w = c2w.to(self.device, torch.float32)
        box = self.hmv.bounds()
        if box is not None:
            margin = BOX_MARGIN * self.hmv.voxel_size
            box = (box[0] - margin, box[1] + margin)
        v, u = torch.meshgrid(
            torch.arange(k.height, device=self.device),
            torch.arange(k.width, device=self.device),
            indexing="ij",
        )
        u, v = u.reshape(-1), v.reshape(-1)
        rgb = torch.zeros(u.numel(), 3, device=self.device)
        depth = torch.zeros(u.numel(), device=self.device)
        for s in range(0, u.numel(), chunk):
            o, d, z = pixel_rays(u[s : s + chunk], v[s : s + chunk], k.fx, k.fy, k.cx, k.cy, c2w)
            far = torch.full((o.shape[0],), far_value, device=self.device)
            near = torch.zeros_like(far)
            if box is not None:
                near, far = clip_to_box(o, d, near, far, *box)
            rr = self.render(o, d, far, near=near)
            idx = rr.kept + s
            hit = rr.out.ok
            rgb[idx[hit]] = rr.out.color[hit]
            depth[idx[hit]] = rr.out.depth[hit] * z[rr.kept[hit]]
        return rgb.reshape(k.height, k.width, 3), depth.reshape(k.height, k.width)

    # -- persistence --------------------------------------------------------------------------------

    def state_dict(self) -> dict:
        return {"hmv": self.hmv.state_dict(), "field": self.field.state_dict()}

    def delta(self, since: tuple[int, int, int], changed: torch.Tensor | None) -> dict:
        """What a map that equalled this one when it held `since` (HashMV.counts) needs to equal it
        again (apply_delta): the voxels and vertices added since, the field rows changed (changed:
        (K,) int64 rows the optimiser changed, None = all) and those of the new vertices, and the
        decoder. O(changes), not O(map), unless changed is None (dense vertex gradients)."""
        n = self.hmv.num_vertices
        new = torch.arange(since[2], n, device=self.device)
        if changed is None:
            ids = torch.arange(n, device=self.device)
        else:
            ids = torch.unique(torch.cat([changed.to(self.device), new]))
        decoder = {k: v.detach().clone() for k, v in self.field.decoder.state_dict().items()}
        return {
            "map_rows": self.hmv.rows_since(since),
            "ids": ids,
            "field_rows": self.field.rows(ids),
            "capacity": self.field.capacity,
            "decoder": decoder,
        }

    def apply_delta(self, delta: dict) -> None:
        """Make this map equal the one `delta` came from (see `delta`)."""
        self.hmv.append(delta["map_rows"])
        self.field.ensure_capacity(delta["capacity"])
        self.field.set_rows(delta["ids"].to(self.device), delta["field_rows"])
        self.field.decoder.load_state_dict(delta["decoder"])

    def load_state_dict(self, state: dict) -> None:
        self.hmv = HashMV.from_state_dict(state["hmv"], device=self.device)
        self.field.load_state_dict(state["field"])

    def memory_stats(self) -> dict:
        decoder_bytes = sum(p.numel() * p.element_size() for p in self.field.decoder.parameters())
        n = self.hmv.num_vertices
        emb_bytes = n * (self.field.sdf_raw.shape[1] + self.field.feat.shape[1]) * 4
        stats = dict(self.hmv.memory_stats())
        stats.update(embedding_mb=emb_bytes / 2**20, decoder_mb=decoder_bytes / 2**20)
        return stats
