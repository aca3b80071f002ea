"""SDF volume rendering of ray samples (the paper's weights, Vox-Fusion's compositing).

Per sample ``o_i = sigmoid(s_i / st) * sigmoid(-s_i / st)``: a bump of height 1/4 at the zero level set whose
width is set by the truncation ``st`` (same units as s: metres, docs/conventions.md section 3). Depth and colour
are the normalised sums ``D = sum(o d) / sum(o)``, ``C = sum(o c) / sum(o)``; ``d`` is the sample's distance
along the unit ray, so D is too (convert with ``z_per_t`` for z-depth images).

The paper's sums assume one step along the whole ray. With two levels the step changes along a ray (1 cm in
dense voxels, 2 cm in sparse ones), and unweighted sums pull D towards the densely sampled side (a plane
rendered through a two-level map, tests/test_volume.py: 9-18 mm off at 0-60 degrees). Passing ``delta`` (the
length of ray each sample stands for, ``RaySamples.delta``) makes the sums quadratures of the continuous
``int o t dt / int o dt`` (under 1 mm there), which equal the paper's sums wherever the step is uniform.

Far from any surface o_i ~ exp(-|s_i| / st) underflows (float32 below |s| / st ~ 100), although D and C, as
ratios, stay well defined. They are computed with the weights of each ray rescaled by one constant (its
largest weight, in the log domain), which the ratios cancel, so every ray with a weighted sample renders and
passes gradients; ``ok`` is False only for rays without one (no valid sample, or none in the band).

The weights have no transmittance: every zero crossing on a ray counts alike. ``surface_band`` optionally keeps
only the samples near the first surface (Vox-Fusion masks the samples more than one truncation behind its first
sign change; the paper also excludes points between the surface and the camera): samples farther than
``surface_band`` metres along the ray from the first + to - crossing get weight 0; rays without such a crossing
keep all samples. With ``delta`` the window edges are soft: a sample keeps the fraction of its cell
``[t - delta / 2, t + delta / 2]`` inside the window, which removes the up to half-a-step bias that a hard edge
gives when the weights are nearly flat across the window (oblique rays). A caller that has already found the
first crossing (``first_crossing``, e.g. to decode colour only inside the band) hands it over as ``crossing``
instead of having it computed twice.
"""

from __future__ import annotations

from typing import NamedTuple, Protocol

import torch

from neuv_slam.render.sampling import (
    PackedSamples,
    RaySamples,
    gather_packed,
    packed_index,
    packed_samples,
)

__all__ = [
    "FieldQuery",
    "RenderOut",
    "SampleMap",
    "corner_ids",
    "first_crossing",
    "first_crossing_packed",
    "ray_sum",
    "render_packed",
    "render_rays",
    "render_samples",
    "sdf_weights",
]


class RenderOut(NamedTuple):
    """Rendered rays.

    depth: (R,) metres along the ray; color: (R, 3); weights: per sample, (R, S) from render_rays and
    (N,) from render_packed: unnormalised o_i, times delta_i and the surface-band coverage when given
    (0 on padding and outside the band; may underflow to 0, see the module docstring); weight_sum:
    (R,) their sum; ok: (R,) bool, the ray has a sample of positive weight factor (rays with ok
    False get depth 0 and colour 0 and pass no gradient).
    """

    depth: torch.Tensor
    color: torch.Tensor
    weights: torch.Tensor
    weight_sum: torch.Tensor
    ok: torch.Tensor


class SampleMap(Protocol):
    """What ``render_samples`` needs from the voxel map (``neuv_slam.map.HashMV`` provides it)."""

    def voxel_vertex_ids(self, level: torch.Tensor, voxel_id: torch.Tensor) -> torch.Tensor: ...

    def voxel_vertex_rows(
        self, level: torch.Tensor, voxel_id: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]: ...

    def local_coords(
        self, points: torch.Tensor, level: torch.Tensor, voxel_id: torch.Tensor
    ) -> torch.Tensor: ...


class FieldQuery(Protocol):
    """What ``render_samples`` needs from the field (``neuv_slam.field.VoxelField`` provides it)."""

    @property
    def records_sparse(self) -> bool: ...

    def query_sdf(
        self, vertex_ids: torch.Tensor, uvw: torch.Tensor, rows: torch.Tensor | None = None
    ) -> torch.Tensor: ...

    def query_color(
        self, vertex_ids: torch.Tensor, uvw: torch.Tensor, rows: torch.Tensor | None = None
    ) -> torch.Tensor: ...


def corner_ids(
    hmv: SampleMap, field: FieldQuery, level: torch.Tensor, voxel_id: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor | None]:
    """The corner vertex ids of samples' voxels, as the field's query takes them.

    level, voxel_id: (N,) int64. Returns (ids (N, 8) int64, rows): global vertex ids and None, or, while
    the field records sparse gradients, the compact form (indices into rows (U,) int64).
    """
    if field.records_sparse:
        rows, ids = hmv.voxel_vertex_rows(level, voxel_id)
        return ids, rows
    return hmv.voxel_vertex_ids(level, voxel_id), None


def sdf_weights(sdf: torch.Tensor, truncation: float) -> torch.Tensor:
    """o = sigmoid(s / st) * sigmoid(-s / st). sdf: (...) metres; truncation: st metres. Returns (...)."""
    x = sdf / truncation
    return torch.sigmoid(x) * torch.sigmoid(-x)


def _log_weights(sdf: torch.Tensor, truncation: float) -> torch.Tensor:
    """log o = log sigmoid(x) + log sigmoid(-x) = -softplus(-x) - softplus(x), finite for every x."""
    x = sdf / truncation
    return -torch.nn.functional.softplus(-x) - torch.nn.functional.softplus(x)


def first_crossing_packed(
    sdf: torch.Tensor, t: torch.Tensor, ray: torch.Tensor, n_rays: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """``first_crossing`` of packed samples: sdf, t (N,) metres; ray (N,) int64 their rays in
    [0, n_rays), ascending, each ray's samples consecutive and in order along it (``packed_index``).
    Returns (t_cross (n_rays,) metres, 0 where none; found (n_rays,) bool). Not differentiable."""
    with torch.no_grad():
        s = sdf.detach()
        n = s.shape[0]
        if n < 2:  # no ray with two samples (e.g. none hit the map): no crossing
            return s.new_zeros(n_rays), torch.zeros(n_rays, dtype=torch.bool, device=s.device)
        change = (ray[1:] == ray[:-1]) & (s[:-1] > 0) & (s[1:] <= 0)
        j = torch.nonzero(change).squeeze(1)
        first = torch.full((n_rays,), n - 1, dtype=torch.int64, device=s.device)
        first = first.scatter_reduce(0, ray[j], j, "amin")
        found = first < n - 1
        i = first.clamp_max(n - 2)
        s0, s1, t0, t1 = s[i], s[i + 1], t[i], t[i + 1]
        t_cross = t0 + (t1 - t0) * s0 / (s0 - s1).clamp_min(1e-30)
        return torch.where(found, t_cross, torch.zeros_like(t_cross)), found


def first_crossing(
    sdf: torch.Tensor, t: torch.Tensor, valid: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Depth of the first + to - sign change of each ray, linearly interpolated between its two samples.

    sdf, t: (R, S) metres; valid: (R, S) bool, valid samples packed first (docs/conventions.md, section 4).
    Returns (t_cross (R,) metres along the ray, 0 where none; found (R,) bool). Not differentiable.
    """
    at = packed_index(valid)
    return first_crossing_packed(gather_packed(sdf, at), gather_packed(t, at), at[0], sdf.shape[0])


def _band_coverage(
    t: torch.Tensor,
    delta: torch.Tensor | None,
    band: float,
    t_cross: torch.Tensor,
    found: torch.Tensor,
) -> torch.Tensor:
    """Fraction of each sample's cell inside [t_cross - band, t_cross + band]; 1 without a crossing.
    All arguments (N,), per sample (t_cross and found those of its ray)."""
    lo, hi = t_cross - band, t_cross + band
    if delta is None:
        inside = ((t >= lo) & (t <= hi)).to(t.dtype)
    else:
        half = 0.5 * delta.detach()
        overlap = torch.minimum(t + half, hi) - torch.maximum(t - half, lo)
        inside = (overlap / (2 * half).clamp_min(1e-30)).clamp(0.0, 1.0)
    return torch.where(found, inside, torch.ones_like(inside))


def _check(sdf: torch.Tensor, rgb: torch.Tensor, t: torch.Tensor, valid: torch.Tensor) -> None:
    if sdf.dim() != 2:
        raise ValueError(f"render_rays: sdf must be (R, S), got {tuple(sdf.shape)}")
    r, s = sdf.shape
    if t.shape != (r, s) or valid.shape != (r, s) or rgb.shape != (r, s, 3):
        raise ValueError(
            f"render_rays: expected t, valid ({r}, {s}) and rgb ({r}, {s}, 3), got "
            f"{tuple(t.shape)}, {tuple(valid.shape)} and {tuple(rgb.shape)}"
        )
    if valid.dtype != torch.bool:
        raise ValueError(f"render_rays: valid must be bool, got {valid.dtype}")


def _check_packed(
    sdf: torch.Tensor, rgb: torch.Tensor, t: torch.Tensor, ray: torch.Tensor, delta
) -> None:
    n = sdf.shape[0]
    if sdf.dim() != 1 or t.shape != (n,) or ray.shape != (n,) or rgb.shape != (n, 3):
        raise ValueError(
            f"render_packed: expected sdf, t, ray (N,) and rgb (N, 3), got {tuple(sdf.shape)}, "
            f"{tuple(t.shape)}, {tuple(ray.shape)} and {tuple(rgb.shape)}"
        )
    if ray.dtype != torch.int64:
        raise ValueError(f"render_packed: ray must be int64, got {ray.dtype}")
    if delta is not None and delta.shape != (n,):
        raise ValueError(f"render_packed: delta must be ({n},), got {tuple(delta.shape)}")


def _check_crossing(
    crossing: tuple[torch.Tensor, torch.Tensor],
    r: int,
    dtype: torch.dtype,
    surface_band: float | None,
) -> None:
    if surface_band is None:
        raise ValueError("render_rays: crossing is only used with a surface_band, got None")
    if len(crossing) != 2:
        raise ValueError(
            f"render_rays: crossing must be (t_cross, found), got {len(crossing)} items"
        )
    t_cross, found = crossing
    if t_cross.shape != (r,) or t_cross.dtype != dtype:
        raise ValueError(
            f"render_rays: crossing t_cross must be ({r},) {dtype}, got shape "
            f"{tuple(t_cross.shape)} dtype {t_cross.dtype}"
        )
    if found.shape != (r,) or found.dtype != torch.bool:
        raise ValueError(
            f"render_rays: crossing found must be ({r},) bool, got shape {tuple(found.shape)} "
            f"dtype {found.dtype}"
        )


def _check_settings(truncation: float, surface_band: float | None) -> None:
    if not truncation > 0:
        raise ValueError(f"render_rays: truncation must be > 0 metres, got {truncation}")
    if surface_band is not None and not surface_band > 0:
        raise ValueError(
            f"render_rays: surface_band must be > 0 metres or None, got {surface_band}"
        )


def ray_sum(x: torch.Tensor, ray: torch.Tensor, n_rays: int) -> torch.Tensor:
    """Per-ray sums (n_rays, ...) of packed per-sample values x (N, ...) of rays ray (N,) int64."""
    return x.new_zeros(n_rays, *x.shape[1:]).index_add(0, ray, x)


def render_packed(
    sdf: torch.Tensor,
    rgb: torch.Tensor,
    t: torch.Tensor,
    ray: torch.Tensor,
    n_rays: int,
    truncation: float,
    delta: torch.Tensor | None = None,
    surface_band: float | None = None,
    crossing: tuple[torch.Tensor, torch.Tensor] | None = None,
) -> RenderOut:
    """``render_rays`` of packed samples, the form tracking, mapping and image rendering use: work
    and memory follow the N valid samples, not the padded R x S.

    sdf, t: (N,) metres; rgb: (N, 3); ray: (N,) int64 each sample's ray in [0, n_rays), ascending,
    each ray's samples consecutive and in order along it (``packed_index``); delta: (N,) metres or None;
    truncation, surface_band: as in render_rays; crossing: ``first_crossing_packed`` of these
    inputs when the caller has it (only with a surface_band). Returns RenderOut of the n_rays rays,
    its weights (N,) per sample.
    """
    _check_packed(sdf, rgb, t, ray, delta)
    _check_settings(truncation, surface_band)
    if crossing is not None:
        _check_crossing(crossing, n_rays, t.dtype, surface_band)
    quad = torch.ones_like(t) if delta is None else delta
    if surface_band is not None:
        t_cross, found = (
            first_crossing_packed(sdf, t, ray, n_rays) if crossing is None else crossing
        )
        quad = quad * _band_coverage(
            t, delta, surface_band, t_cross.index_select(0, ray), found.index_select(0, ray)
        )
    used = quad > 0
    log_w = _log_weights(sdf, truncation) + torch.log(
        torch.where(used, quad, torch.ones_like(quad))
    )
    log_w = torch.where(used, log_w, torch.full_like(log_w, -torch.inf))
    top = torch.full((n_rays,), -torch.inf, dtype=t.dtype, device=t.device)
    top = top.scatter_reduce(0, ray, log_w.detach(), "amax")
    ok = torch.isfinite(top)
    # The shift is one constant per ray: the normalised sums below do not depend on it.
    rel = torch.exp(log_w - torch.where(ok, top, torch.zeros_like(top)).index_select(0, ray))
    rel_sum = ray_sum(rel, ray, n_rays).clamp_min(1.0)  # >= 1 (the top sample) wherever ok
    depth = torch.where(ok, ray_sum(rel * t, ray, n_rays) / rel_sum, torch.zeros_like(rel_sum))
    color = ray_sum(rel[:, None] * rgb, ray, n_rays) / rel_sum[:, None]
    color = torch.where(ok[:, None], color, torch.zeros_like(color))
    weights = torch.where(used, sdf_weights(sdf, truncation) * quad, torch.zeros_like(sdf))
    return RenderOut(depth, color, weights, ray_sum(weights, ray, n_rays), ok)


def render_rays(
    sdf: torch.Tensor,
    rgb: torch.Tensor,
    t: torch.Tensor,
    valid: torch.Tensor,
    truncation: float,
    delta: torch.Tensor | None = None,
    surface_band: float | None = None,
    crossing: tuple[torch.Tensor, torch.Tensor] | None = None,
) -> RenderOut:
    """Depth and colour of rays from their samples.

    sdf: (R, S) metres; rgb: (R, S, 3) colours in [0, 1]; t: (R, S) metres along the unit ray; valid: (R, S)
    bool (padding False, values there are ignored even if NaN); truncation: st in metres (> 0);
    delta: (R, S) metres of ray per sample (quadrature weights, see the module docstring) or None for the
    paper's unweighted sums; surface_band: metres along the ray around the first surface (see the module
    docstring), None = all samples; crossing: ``first_crossing(sdf, t, valid)`` of these very inputs,
    (t_cross (R,) metres, found (R,) bool), when the caller has it (only with a surface_band; None =
    computed here). Returns RenderOut (weights (R, S)); gradients flow to sdf and rgb (t is a constant
    of the sampling). The padded form of ``render_packed``, which does the work.
    """
    _check(sdf, rgb, t, valid)
    if delta is not None and delta.shape != sdf.shape:
        raise ValueError(f"render_rays: delta must be {tuple(sdf.shape)}, got {tuple(delta.shape)}")
    at = packed_index(valid)
    out = render_packed(
        gather_packed(sdf, at),
        gather_packed(rgb, at),
        gather_packed(t, at),
        at[0],
        sdf.shape[0],
        truncation,
        None if delta is None else gather_packed(delta, at),
        surface_band,
        crossing,
    )
    return out._replace(weights=out.weights.new_zeros(sdf.shape).index_put(at, out.weights))


def render_samples(
    hmv: SampleMap,
    field: FieldQuery,
    samples: RaySamples,
    rays_o: torch.Tensor,
    rays_d: torch.Tensor,
    truncation: float,
    surface_band: float | None = None,
) -> tuple[RenderOut, torch.Tensor, PackedSamples]:
    """The rendering of a ray batch from its samples: the field queried at each valid sample, then
    ``render_packed``. This is the one path tracking, mapping and image rendering take.

    samples: ``sample_rays``' result for these rays (computed without gradients); rays_o, rays_d:
    (R, 3) world metres and unit directions of the whole batch: the sample points are recomputed as
    ``o + t d`` from them so that gradients reach the rays (the pose). truncation: the weights' width
    st in metres; surface_band: metres around the first crossing (see the module docstring) or None.
    With a band, colour is decoded only for samples that can carry weight (inside the band around
    the first crossing, or on rays without one): the others weigh 0, and skipping them removes most
    of the decoder's cost. Returns (RenderOut of the R' rows of samples, its weights (N,); sdf (N,)
    metres; the N valid samples as flat lists, ``packed_samples(samples)``).
    """
    packed = packed_samples(samples)
    ray, t, delta, level, vid = packed
    n_rays = samples.t.shape[0]
    origin = samples.ray_index.index_select(0, ray)
    points = rays_o.index_select(0, origin) + t[:, None] * rays_d.index_select(0, origin)
    ids, rows = corner_ids(hmv, field, level, vid)
    uvw = hmv.local_coords(points, level, vid)
    sdf = field.query_sdf(ids, uvw, rows)
    crossing = None
    if surface_band is None:
        rgb = field.query_color(ids, uvw, rows)
    else:
        crossing = first_crossing_packed(sdf, t, ray, n_rays)  # render_packed's band needs it too
        t_cross, found = crossing
        half = 0.5 * delta
        # Inclusive edges: a superset of render_packed's band (whose edge samples weigh 0). Keep
        # it so: the decoder's batch size changes float rounding and with it the trajectories.
        near_band = (t + half >= (t_cross - surface_band).index_select(0, ray)) & (
            t - half <= (t_cross + surface_band).index_select(0, ray)
        )
        pick = torch.nonzero(near_band | ~found.index_select(0, ray)).squeeze(1)
        rgb = t.new_zeros(t.shape[0], 3).index_put(
            (pick,), field.query_color(ids.index_select(0, pick), uvw.index_select(0, pick), rows)
        )
    out = render_packed(
        sdf, rgb, t, ray, n_rays, truncation, delta, surface_band=surface_band, crossing=crossing
    )
    return out, sdf, packed
