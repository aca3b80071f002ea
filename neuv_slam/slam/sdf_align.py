"""Point-to-SDF alignment: the cheap first stage of tracking (tracking.sdf_iters).

The frame's depth back-projected at some pixels gives points on the observed surface, and at the
right pose the map's SDF is zero at every one of them. Gauss-Newton on the residuals SDF(T p)
(metres), with Huber weights, moves the pose towards there: frame-to-model alignment against the
SDF itself, as KinectFusion-style SDF trackers do (Bylow et al., RSS 2013). One iteration queries
the field once per point, where rendering a ray queries it at every sample, so it costs a fraction
of a rendering iteration; the rendering tracker (slam.tracker) then starts near its minimum.

Only points inside allocated voxels whose SDF is within `band` of zero take part: further out the
field is pulled to the truncation (free space), flat, with no gradient towards the surface.
"""

from __future__ import annotations

import torch

from neuv_slam.field.interp import interpolate, interpolate_corners, interpolate_derivatives
from neuv_slam.field.vdf import VoxelField
from neuv_slam.geometry import se3_exp
from neuv_slam.map.hashmv import HashMV

__all__ = ["align_to_sdf", "field_sdf_gradient", "sdf_and_gradient", "sdf_residuals"]

# Fewer points than this on the surface band: no step (the pose is not constrained).
MIN_POINTS = 50


def field_sdf_gradient(
    field: VoxelField, vertex_ids: torch.Tensor, uvw: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """The field's activated SDF (N,) metres at points given as in ``VoxelField.query_sdf``
    (vertex_ids (N, 8) int64, uvw (N, 3)) and its gradient d sdf / d uvw (N, 3), computed
    forward, without a graph. With the ``post`` and ``none`` activations both equal a backward
    pass through query_sdf bit for bit (tests/test_sdf_align.py), for ``pre`` within rounding."""
    with torch.no_grad():
        raw, uvw = field.sdf_raw, uvw.to(field.sdf_raw.dtype)
        if field.activation == "pre":
            corners = torch.tanh(raw.index_select(0, vertex_ids.reshape(-1))).reshape(-1, 8, 1)
            own = torch.arange(corners.numel(), device=uvw.device).view(-1, 8)  # each its corners
            grads = interpolate_derivatives(corners.view(-1, 1), own, uvw)
            return interpolate_corners(corners, uvw)[:, 0], torch.cat(grads, 1)
        s = interpolate(raw, vertex_ids, uvw)[:, 0]
        grads = [e[:, 0] for e in interpolate_derivatives(raw, vertex_ids, uvw)]
        if field.activation == "none":
            return s, torch.stack(grads, 1)
        sdf = torch.tanh(s)
        # tanh's derivative by autograd's own kernel (1 - y^2 in one rounding, not two)
        slope = torch.ops.aten.tanh_backward(torch.ones_like(sdf), sdf)
        return sdf, torch.stack([g * slope for g in grads], 1)


def sdf_and_gradient(
    hmv: HashMV, field: VoxelField, points: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The field's SDF and its spatial gradient at world points (N, 3) metres.

    Returns index (M,) int64 of the points inside allocated voxels, sdf (M,) metres there and
    grad (M, 3) d sdf / d point (world axes), on the field's device. Computed forward
    (field_sdf_gradient), equal bit for bit to a backward pass through field.query_points, at a
    third of its cost.
    """
    dev = field.sdf_raw.device
    level, voxel_id = hmv.locate(points)
    index = torch.nonzero(level >= 0).squeeze(1)
    lv, vid = level.index_select(0, index), voxel_id.index_select(0, index)
    ids = hmv.voxel_vertex_ids(lv, vid).to(dev)
    inside = points.detach().to(index.device).index_select(0, index)
    sdf, grad_uvw = field_sdf_gradient(field, ids, hmv.local_coords(inside, lv, vid).to(dev))
    # Through HashMV.local_coords, uvw = p / dense_size / edge - key, edge 2 (sparse) or 1 (dense)
    # dense edges, divided in autograd's order; its clamp passes every gradient of a point in its
    # own voxel, whose uvw lies in [0, 1].
    edge = (2 - lv.to(dev)).to(grad_uvw.dtype)[:, None]
    return index.to(dev), sdf, grad_uvw / edge / hmv.dense_size


def sdf_residuals(
    hmv: HashMV, field: VoxelField, pts_cam: torch.Tensor, c2w: torch.Tensor, band: float
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Residuals and their Jacobian for the camera-frame update c2w @ exp(xi).

    pts_cam: (N, 3) camera-frame points (OpenCV axes, metres); c2w: (4, 4); band: metres.
    Returns index (M,) of the points used (in voxels, |sdf| < band), r (M,) their SDF in metres
    and J (M, 6) d r / d xi at xi = 0, xi = (rho, phi) as in geometry.se3_exp.
    """
    rot = c2w[:3, :3]
    index, s, grad = sdf_and_gradient(hmv, field, pts_cam @ rot.T + c2w[:3, 3])
    near = torch.nonzero(s.abs() < band).squeeze(1)
    index, s, grad = (t.index_select(0, near) for t in (index, s, grad))
    # p_world = R (x + phi x x + rho) + t to first order: d/d rho = R, d/d phi = -R [x]_x, so
    # grad . d p = (R^T grad) . rho + (x cross R^T grad) . phi.
    g_cam = grad @ rot
    jac = torch.cat([g_cam, torch.linalg.cross(pts_cam.index_select(0, index), g_cam)], dim=1)
    return index, s, jac


def align_to_sdf(
    hmv: HashMV,
    field: VoxelField,
    pts_cam: torch.Tensor,
    c2w: torch.Tensor,
    iters: int,
    band: float,
    huber: float,
    early_stop: float = 0.0,
) -> torch.Tensor:
    """The pose c2w (4, 4) moved by up to `iters` Gauss-Newton steps on sdf_residuals with Huber
    weights (residuals beyond `huber` metres count linearly). Stops early when fewer than
    MIN_POINTS points take part, or after a step below early_stop in every coordinate of xi.
    pts_cam: (N, 3) camera-frame points of the frame's depth. The 6 x 6 solve is in float64, as
    in slam.gauss_newton."""
    for _ in range(iters):
        _, r, jac = sdf_residuals(hmv, field, pts_cam, c2w, band)
        if r.numel() < MIN_POINTS:
            break
        r, jac = r.double(), jac.double()
        w = (huber / r.abs().clamp_min(1e-12)).clamp(max=1.0)
        jw = jac.T * w
        jtj = jw @ jac
        eye = torch.eye(6, dtype=jtj.dtype, device=jtj.device)
        # A relative and an absolute floor on the diagonal: points on one plane leave three
        # directions unconstrained.
        jtj = jtj + 1e-6 * torch.diag(jtj.diagonal()) + 1e-9 * eye
        delta = -torch.linalg.solve(jtj, jw @ r).to(c2w.dtype)
        c2w = c2w @ se3_exp(delta)
        if delta.abs().max() < early_stop:
            break
    return c2w
