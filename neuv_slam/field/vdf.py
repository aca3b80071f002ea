"""VDF: the voxel distance field of NeuV-SLAM (docs/conventions.md, section 3).

Every hashMV vertex carries a raw SDF value and a colour feature vector. A point is queried from the 8
vertices of the voxel that owns it: the SDF by trilinear interpolation plus an activation, the colour by
decoding the interpolated feature with a small MLP. Geometry has no network.

- SDF activation (``activation``): ``post`` s = tanh(interp(raw)) (the paper's choice, after DVGO),
  ``pre`` s = interp(tanh(raw)), ``none`` s = interp(raw). ``s`` is in metres; tanh bounds it to
  (-1, 1) m, far wider than any truncation band, so the bound never binds near a surface.
- New rows: raw SDF 0 (``s = 0``: the ``sdf_init: zero`` ablation) and features N(0, 0.01^2), the
  Vox-Fusion embedding initialisation: small enough that the decoder starts near its mean colour, and
  random so that the first layer's weights get gradients from the first step. With ``sdf_init: depth``
  the mapper overwrites the SDF of new vertices with ``set_sdf(ids, sdf_from_depth(...))``.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from contextlib import contextmanager
from typing import TYPE_CHECKING, Literal

import torch
from torch import nn

from neuv_slam.field.interp import interpolate, interpolate_corners
from neuv_slam.field.storage import grow_parameter, grown_capacity
from neuv_slam.geometry import invert_pose, transform_points

if TYPE_CHECKING:
    from neuv_slam.map.hashmv import HashMV

__all__ = ["ColorDecoder", "SdfActivation", "VoxelField", "sdf_from_depth"]

SdfActivation = Literal["post", "pre", "none"]
_ACTIVATIONS = ("post", "pre", "none")
# |s| < 1 m is tanh's range; atanh of the clamped value (~6.1) keeps set_sdf finite.
_ATANH_LIMIT = 1.0 - 1e-5


def _linear(n_in: int, n_out: int, gen: torch.Generator) -> nn.Linear:
    """nn.Linear with its default initialisation (kaiming-uniform weights with a = sqrt(5), bias
    uniform in +-1/sqrt(n_in)) drawn from gen; built on the meta device so that nothing is drawn
    from the global random state."""
    layer = nn.Linear(n_in, n_out, device="meta").to_empty(device="cpu")
    with torch.no_grad():
        nn.init.kaiming_uniform_(layer.weight, a=math.sqrt(5), generator=gen)
        bound = 1.0 / math.sqrt(n_in)
        nn.init.uniform_(layer.bias, -bound, bound, generator=gen)
    return layer


class ColorDecoder(nn.Module):
    """Colour MLP G: feature (N, F) -> RGB (N, 3) in [0, 1].

    ``layers`` counts Linear layers: 3 = two hidden layers of width ``hidden`` (ReLU) plus the output
    layer, followed by a sigmoid.
    """

    def __init__(
        self,
        feature_dim: int = 16,
        hidden: int = 32,
        layers: int = 3,
        generator: torch.Generator | None = None,
    ) -> None:
        """generator: a CPU generator for the initial weights (nn.Linear's default scheme), so
        that they do not depend on, nor advance, torch's global random state."""
        super().__init__()
        if feature_dim < 1 or hidden < 1 or layers < 1:
            raise ValueError(
                "ColorDecoder: feature_dim, hidden and layers must be >= 1, got "
                f"{feature_dim}, {hidden}, {layers}"
            )
        widths = [feature_dim] + [hidden] * (layers - 1) + [3]
        mods: list[nn.Module] = []
        gen = torch.Generator().manual_seed(0) if generator is None else generator
        for i in range(layers):
            mods.append(_linear(widths[i], widths[i + 1], gen))
            if i < layers - 1:
                # In place on the Linear's output, which its backward does not need: one (N,
                # hidden) buffer fewer to allocate and fill, the same values (docs/results.md,
                # "2026-12-18 (fourth session)").
                mods.append(nn.ReLU(inplace=True))
        self.net = nn.Sequential(*mods)

    def forward(self, feat: torch.Tensor) -> torch.Tensor:
        """feat: (N, F) interpolated colour features. Returns (N, 3) RGB in [0, 1]."""
        return torch.sigmoid(self.net(feat))


class VoxelField(nn.Module):
    """Per-vertex raw SDF and colour features of a hashMV map, plus the colour decoder.

    Parameters ``sdf_raw: (capacity, 1)`` and ``feat: (capacity, F)``; rows are vertex ids of the map.
    The capacity grows by doubling (``ensure_capacity``); row ``i`` is meaningful once the map has
    allocated vertex ``i``.

    ``sparse_grad``: while autograd records, ``sdf_raw``/``feat`` are read with ``F.embedding(...,
    sparse=True)``, so their gradients are sparse COO tensors over the rows a batch touched (for
    ``torch.optim.SparseAdam``) instead of dense (capacity, C) tensors: backward and optimiser step
    then cost O(batch), not O(map).
    """

    def __init__(
        self,
        feature_dim: int = 16,
        hidden: int = 32,
        layers: int = 3,
        activation: SdfActivation = "post",
        initial_capacity: int = 4096,
        device: torch.device | str = "cpu",
        dtype: torch.dtype = torch.float32,
        feat_init_std: float = 1e-2,
        sparse_grad: bool = False,
        generator: torch.Generator | None = None,
    ) -> None:
        """generator: the CPU generator every random initial value is drawn from (decoder weights,
        the features of new rows); default: a fresh one seeded with 0."""
        super().__init__()
        if activation not in _ACTIVATIONS:
            raise ValueError(
                f"VoxelField: activation must be one of {_ACTIVATIONS}, got {activation!r}"
            )
        if initial_capacity < 1:
            raise ValueError(f"VoxelField: initial_capacity must be >= 1, got {initial_capacity}")
        self.activation = activation
        self.feature_dim = feature_dim
        self.sparse_grad = sparse_grad
        self.feat_init_std = feat_init_std
        self.gen = torch.Generator().manual_seed(0) if generator is None else generator
        self.decoder = ColorDecoder(feature_dim, hidden, layers, self.gen).to(device, dtype)
        self.sdf_raw = nn.Parameter(torch.zeros(initial_capacity, 1, device=device, dtype=dtype))
        self.feat = nn.Parameter(self._new_features(initial_capacity, device, dtype))

    @property
    def capacity(self) -> int:
        return self.sdf_raw.shape[0]

    @contextmanager
    def frozen(self) -> Iterator[None]:
        """No gradient reaches the field's parameters inside (tracking optimises the pose alone, and
        skips the parameters' backward work); each gets its own setting back afterwards."""
        params = list(self.parameters())
        before = [p.requires_grad for p in params]
        for p in params:
            p.requires_grad_(False)
        try:
            yield
        finally:
            for p, was in zip(params, before, strict=True):
                p.requires_grad_(was)

    def ensure_capacity(
        self, num_vertices: int, optimizer: torch.optim.Optimizer | None = None
    ) -> bool:
        """Grow (by doubling) until ``num_vertices`` rows fit; returns whether it grew.

        optimizer: an optimizer holding ``sdf_raw``/``feat``; it is pointed at the new parameters and
        keeps its state for the old rows (see ``storage.grow_parameter``).
        """
        capacity = grown_capacity(self.capacity, num_vertices)
        if capacity == self.capacity:
            return False
        self.sdf_raw = grow_parameter(
            self.sdf_raw, capacity, lambda n, p: p.new_zeros(n, 1), optimizer
        )
        self.feat = grow_parameter(
            self.feat, capacity, lambda n, p: self._new_features(n, p.device, p.dtype), optimizer
        )
        return True

    def _new_features(self, n: int, device: torch.device | str, dtype: torch.dtype) -> torch.Tensor:
        """(n, F) initial colour features, N(0, feat_init_std^2), drawn from the field's generator."""
        x = torch.randn(n, self.feature_dim, generator=self.gen, dtype=dtype)
        return (self.feat_init_std * x).to(device)

    def _check_query(
        self, vertex_ids: torch.Tensor, uvw: torch.Tensor, rows: torch.Tensor | None
    ) -> None:
        if vertex_ids.dim() != 2 or vertex_ids.shape[1] != 8 or vertex_ids.dtype != torch.int64:
            raise ValueError(
                "VoxelField.query: vertex_ids must be (N, 8) int64, got shape "
                f"{tuple(vertex_ids.shape)} dtype {vertex_ids.dtype}"
            )
        if uvw.shape != (vertex_ids.shape[0], 3):
            raise ValueError(
                f"VoxelField.query: uvw must be ({vertex_ids.shape[0]}, 3), got {tuple(uvw.shape)}"
            )
        if rows is not None and (rows.dim() != 1 or rows.dtype != torch.int64):
            raise ValueError(
                f"VoxelField.query: rows must be (U,) int64, got shape {tuple(rows.shape)} "
                f"dtype {rows.dtype}"
            )

    @property
    def records_sparse(self) -> bool:
        """Whether a query now records sparse gradients for the vertex parameters (callers then pass
        the compact ``rows`` form, which keeps the gradient's row count at the batch's)."""
        return self.sparse_grad and self.sdf_raw.requires_grad and torch.is_grad_enabled()

    def _table(
        self, param: nn.Parameter, vertex_ids: torch.Tensor, rows: torch.Tensor | None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """(values, ids): a per-vertex table and ids into it with values[ids] == param[global ids]."""
        sparse = self.records_sparse and param.requires_grad
        if rows is None:
            if not sparse:
                return param, vertex_ids
            rows, vertex_ids = torch.unique(vertex_ids, return_inverse=True)
        if sparse:
            return nn.functional.embedding(rows, param, sparse=True), vertex_ids
        return param.index_select(0, rows), vertex_ids

    def query_sdf(
        self, vertex_ids: torch.Tensor, uvw: torch.Tensor, rows: torch.Tensor | None = None
    ) -> torch.Tensor:
        """Activated SDF at points.

        vertex_ids: (N, 8) int64 ids of each point's voxel corners (each < capacity; not range-checked
        here, this is the rendering hot path), or with ``rows`` (U,) int64 vertex ids, indices into
        rows (the compact form of ``HashMV.voxel_vertex_rows``). uvw: (N, 3) local coordinates in
        [0, 1]. Returns (N,) SDF in metres, differentiable to ``sdf_raw`` and ``uvw``.
        """
        self._check_query(vertex_ids, uvw, rows)
        uvw = uvw.to(self.sdf_raw.dtype)
        table, ids = self._table(self.sdf_raw, vertex_ids, rows)
        if self.activation == "pre":
            corners = table.index_select(0, ids.reshape(-1)).reshape(-1, 8, 1)
            return interpolate_corners(torch.tanh(corners), uvw)[:, 0]
        s = interpolate(table, ids, uvw)[:, 0]
        return torch.tanh(s) if self.activation == "post" else s

    def query_color(
        self, vertex_ids: torch.Tensor, uvw: torch.Tensor, rows: torch.Tensor | None = None
    ) -> torch.Tensor:
        """Decoded colour at points given as in ``query_sdf``. Returns (N, 3) RGB in [0, 1]."""
        self._check_query(vertex_ids, uvw, rows)
        table, ids = self._table(self.feat, vertex_ids, rows)
        return self.decoder(interpolate(table, ids, uvw.to(self.feat.dtype)))

    def query(
        self, vertex_ids: torch.Tensor, uvw: torch.Tensor, rows: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """SDF (N,) metres and RGB (N, 3) in [0, 1] at points given as in ``query_sdf``."""
        return self.query_sdf(vertex_ids, uvw, rows), self.query_color(vertex_ids, uvw, rows)

    def query_points(
        self, hmv: HashMV, points: torch.Tensor, color: bool = True
    ) -> tuple[torch.Tensor, torch.Tensor | None, torch.Tensor]:
        """Query world points through the map's ownership rule (dense voxel first, then sparse).

        hmv: the ``HashMV`` whose vertex ids index this field; points: (N, 3) world metres.
        Returns, on the field's device, sdf (N,) metres, rgb (N, 3) in [0, 1] (None with
        color=False: the decoder is skipped) and valid (N,) bool; points in no allocated voxel are
        invalid and get sdf 0 and rgb 0 (mask them, they carry no information).
        """
        level, voxel_id = hmv.locate(points)
        dev, dtype = self.sdf_raw.device, self.sdf_raw.dtype
        valid = level >= 0
        sdf = torch.zeros(points.shape[0], device=dev, dtype=dtype)
        rgb = torch.zeros(points.shape[0], 3, device=dev, dtype=dtype) if color else None
        if bool(valid.any()):
            lv, vid = level[valid], voxel_id[valid]
            ids = hmv.voxel_vertex_ids(lv, vid).to(dev)
            uvw = hmv.local_coords(points.to(valid.device)[valid], lv, vid).to(dev)
            sdf = sdf.index_put((valid.to(dev),), self.query_sdf(ids, uvw))
            if color:
                rgb = rgb.index_put((valid.to(dev),), self.query_color(ids, uvw))
        return sdf, rgb, valid.to(dev)

    def set_sdf(self, vertex_ids: torch.Tensor, sdf: torch.Tensor) -> None:
        """Write vertex SDF values so that the activated field equals ``sdf`` at those vertices.

        vertex_ids: (M,) int64 in [0, capacity); sdf: (M,) metres, finite. For ``post``/``pre`` the raw
        value is atanh(s) with |s| clamped below 1 m (tanh's range); for ``none`` it is s itself.
        Not recorded by autograd.
        """
        if vertex_ids.dim() != 1 or vertex_ids.dtype != torch.int64:
            raise ValueError(
                f"VoxelField.set_sdf: vertex_ids must be (M,) int64, got shape "
                f"{tuple(vertex_ids.shape)} dtype {vertex_ids.dtype}"
            )
        if sdf.shape != vertex_ids.shape:
            raise ValueError(
                f"VoxelField.set_sdf: sdf must be {tuple(vertex_ids.shape)}, got {tuple(sdf.shape)}"
            )
        if vertex_ids.numel() == 0:
            return
        if bool((vertex_ids < 0).any()) or int(vertex_ids.max()) >= self.capacity:
            raise ValueError(
                f"VoxelField.set_sdf: vertex ids must lie in [0, {self.capacity}); got "
                f"[{int(vertex_ids.min())}, {int(vertex_ids.max())}] (call ensure_capacity first)"
            )
        if not bool(torch.isfinite(sdf).all()):
            raise ValueError("VoxelField.set_sdf: sdf contains NaN or Inf")
        s = sdf.to(self.sdf_raw.dtype)
        if self.activation != "none":
            s = torch.atanh(s.clamp(-_ATANH_LIMIT, _ATANH_LIMIT))
        with torch.no_grad():
            self.sdf_raw[vertex_ids.to(self.sdf_raw.device), 0] = s.to(self.sdf_raw.device)

    def rows(self, vertex_ids: torch.Tensor) -> dict[str, torch.Tensor]:
        """Copies of the raw SDF (K, 1) and features (K, F) of vertex rows (K,) int64."""
        with torch.no_grad():
            return {
                "sdf_raw": self.sdf_raw[vertex_ids].clone(),
                "feat": self.feat[vertex_ids].clone(),
            }

    def set_rows(self, vertex_ids: torch.Tensor, rows: dict[str, torch.Tensor]) -> None:
        """Write rows as `rows` gave them (another field's): vertex_ids (K,) int64 < capacity."""
        with torch.no_grad():
            self.sdf_raw[vertex_ids] = rows["sdf_raw"].to(self.sdf_raw.device)
            self.feat[vertex_ids] = rows["feat"].to(self.feat.device)

    def load_state_dict(self, state_dict, strict: bool = True, assign: bool = False):
        """As ``nn.Module.load_state_dict``, first resizing ``sdf_raw``/``feat`` to the saved capacity."""
        for name in ("sdf_raw", "feat"):
            if name in state_dict:
                saved = state_dict[name]
                mine = getattr(self, name)
                if saved.dim() != 2 or saved.shape[1] != mine.shape[1]:
                    raise ValueError(
                        f"VoxelField.load_state_dict: '{name}' has shape {tuple(saved.shape)}, "
                        f"expected (rows, {mine.shape[1]})"
                    )
                setattr(self, name, nn.Parameter(mine.new_empty(saved.shape)))
        return super().load_state_dict(state_dict, strict=strict, assign=assign)

    def memory_bytes(self) -> int:
        """Bytes held by the vertex parameters and the decoder (whole capacity, not just used rows)."""
        return sum(p.numel() * p.element_size() for p in self.parameters())


def sdf_from_depth(
    vertex_xyz: torch.Tensor,
    depth: torch.Tensor,
    fx: float,
    fy: float,
    cx: float,
    cy: float,
    c2w: torch.Tensor,
    truncation: float,
    band_scale: float = 4.0,
) -> torch.Tensor:
    """Initial SDF of vertices from one depth frame (projective distance, clipped).

    vertex_xyz: (M, 3) world metres; depth: (H, W) z-depth metres, 0 = invalid; fx, fy, cx, cy: pixels;
    c2w: (4, 4) camera-to-world, OpenCV axes; truncation: metres (> 0).
    Returns (M,) metres in [-band, band], band = band_scale * truncation (default 4 x 0.05 = 0.2 m, one
    sparse voxel edge: wide enough that a corner of a voxel crossed by the surface keeps its distance,
    so the first zero crossing lands where the frame saw the surface, and far inside tanh's 1 m range).

    Each vertex is projected to its nearest pixel; the value is the distance along the unit ray from
    the vertex to the observed surface, ``(d - z) * |(x/z, y/z, 1)|``, the same quantity the SDF loss
    targets (observed minus sample depth along the ray). Vertices behind the camera, outside the image
    or on invalid depth get ``+band``: unknown space is declared free rather than occupied, because a
    wrong "free" only delays a surface that later frames then create, while a wrong "occupied" puts an
    occluder in front of later cameras and corrupts their rendered depth (and so tracking).
    """
    if vertex_xyz.dim() != 2 or vertex_xyz.shape[1] != 3 or not vertex_xyz.is_floating_point():
        raise ValueError(
            f"sdf_from_depth: vertex_xyz must be (M, 3) float, got {tuple(vertex_xyz.shape)}"
        )
    if depth.dim() != 2:
        raise ValueError(f"sdf_from_depth: depth must be (H, W), got {tuple(depth.shape)}")
    if c2w.shape != (4, 4):
        raise ValueError(f"sdf_from_depth: c2w must be (4, 4), got {tuple(c2w.shape)}")
    if not truncation > 0 or not band_scale > 0:
        raise ValueError(
            f"sdf_from_depth: truncation and band_scale must be > 0, got {truncation}, {band_scale}"
        )
    band = band_scale * truncation
    h, w = depth.shape
    c2w = c2w.to(device=vertex_xyz.device, dtype=vertex_xyz.dtype)
    p = transform_points(invert_pose(c2w), vertex_xyz)
    z = p[:, 2]
    in_front = z > 1e-6
    z_safe = torch.where(in_front, z, torch.ones_like(z))
    xn, yn = p[:, 0] / z_safe, p[:, 1] / z_safe
    u = torch.round(fx * xn + cx)
    v = torch.round(fy * yn + cy)
    inside = in_front & (u >= 0) & (u <= w - 1) & (v >= 0) & (v <= h - 1)
    ui = torch.where(inside, u, torch.zeros_like(u)).long()
    vi = torch.where(inside, v, torch.zeros_like(v)).long()
    d = depth.to(vertex_xyz.device, vertex_xyz.dtype)[vi, ui]
    observed = inside & (d > 0) & torch.isfinite(d)
    ray_scale = torch.sqrt(xn * xn + yn * yn + 1.0)
    sdf = ((d - z) * ray_scale).clamp(-band, band)
    return torch.where(observed, sdf, torch.full_like(sdf, band))
