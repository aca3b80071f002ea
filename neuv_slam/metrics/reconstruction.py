"""Mesh reconstruction metrics (Acc, Comp, Comp. Ratio) and view culling, NICE-SLAM conventions.

Protocol (as NICE-SLAM's eval_recon.py): `n_points` points are sampled uniformly (by area) on each
mesh surface; Acc = mean distance from each reconstruction point to its nearest GT point, Comp =
mean distance from each GT point to its nearest reconstruction point, both in cm; Comp. Ratio = % of
GT points closer than `threshold` (5 cm) to the reconstruction; chamfer-L1 = (Acc + Comp) / 2.
The reconstruction is sampled with `seed`, the GT with `seed + 1`, so a mesh compared with itself
gives the sampling floor (about half the mean point spacing), not an artificial exact zero.

Culling (`cull_mesh`) restricts a mesh to what the sequence observed, before the metrics: a vertex
is observed if at least one camera sees it (mode "frustum", as NICE-SLAM's cull_mesh.py) and, in
mode "frustum_depth", it is also not hidden behind that camera's observed surface by more than
`depth_margin` (the depth test: z_vertex <= depth(pixel) + margin, with invalid depth = not
observed). A face is kept when all three of its vertices are observed (NICE-SLAM's rule).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Literal

import numpy as np
import trimesh
from scipy.spatial import cKDTree

__all__ = [
    "cull_mesh",
    "icp_align",
    "observed_vertex_mask",
    "point_metrics",
    "reconstruction_metrics",
    "sample_surface",
]

OPEN3D_INSTALL = "pip install open3d-cpu  (or: pip install open3d)"


def _check_mesh(name: str, mesh) -> trimesh.Trimesh:
    if not isinstance(mesh, trimesh.Trimesh):
        raise ValueError(f"{name}: expected a trimesh.Trimesh, got {type(mesh).__name__}")
    if len(mesh.faces) == 0 or not mesh.area > 0:
        raise ValueError(f"{name}: mesh has no surface ({len(mesh.faces)} faces, area {mesh.area})")
    return mesh


def _check_points(name: str, pts) -> np.ndarray:
    pts = np.asarray(pts, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) == 0:
        raise ValueError(f"{name}: expected (N>0, 3) points, got shape {pts.shape}")
    if not np.isfinite(pts).all():
        raise ValueError(f"{name}: points contain non-finite values")
    return pts


def sample_surface(mesh: trimesh.Trimesh, n_points: int, seed: int) -> np.ndarray:
    """(n_points, 3) points sampled uniformly by area on the mesh surface, reproducible by seed."""
    mesh = _check_mesh("mesh", mesh)
    points, _ = trimesh.sample.sample_surface(mesh, int(n_points), seed=seed)
    return np.asarray(points, dtype=np.float64)


def point_metrics(rec_points: np.ndarray, gt_points: np.ndarray, threshold: float = 0.05) -> dict:
    """Acc / Comp / chamfer-L1 (cm) and Comp. Ratio (%) between two point sets.

    rec_points: (N, 3), gt_points: (M, 3) metres. threshold: metres (strict: distance < threshold).
    """
    rec = _check_points("rec_points", rec_points)
    gt = _check_points("gt_points", gt_points)
    if not threshold > 0:
        raise ValueError(f"threshold must be > 0 metres, got {threshold}")
    d_rec, _ = cKDTree(gt).query(rec, workers=-1)
    d_gt, _ = cKDTree(rec).query(gt, workers=-1)
    acc, comp = 100.0 * float(d_rec.mean()), 100.0 * float(d_gt.mean())
    return {
        "acc_cm": acc,
        "comp_cm": comp,
        "chamfer_l1_cm": (acc + comp) / 2,
        "comp_ratio_pct": 100.0 * float((d_gt < threshold).mean()),
    }


def icp_align(
    source: np.ndarray,
    target: np.ndarray,
    max_distance: float = 0.05,
    init: np.ndarray | None = None,
    max_iter: int = 50,
) -> tuple[np.ndarray, dict]:
    """Point-to-point ICP (open3d) mapping source (N, 3) onto target (M, 3), metres.

    Returns T (4, 4) with target ~ T source, and open3d's fitness / inlier_rmse.
    """
    try:
        import open3d as o3d
    except ImportError as e:
        raise ImportError(
            f"ICP alignment needs open3d, which is not installed: {OPEN3D_INSTALL}"
        ) from e
    src = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(_check_points("source", source)))
    tgt = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(_check_points("target", target)))
    result = o3d.pipelines.registration.registration_icp(
        src,
        tgt,
        max_distance,
        np.eye(4) if init is None else np.asarray(init, dtype=np.float64),
        o3d.pipelines.registration.TransformationEstimationPointToPoint(),
        o3d.pipelines.registration.ICPConvergenceCriteria(max_iteration=max_iter),
    )
    info = {"fitness": float(result.fitness), "inlier_rmse": float(result.inlier_rmse)}
    return np.array(result.transformation), info


def reconstruction_metrics(
    rec_mesh: trimesh.Trimesh,
    gt_mesh: trimesh.Trimesh,
    n_points: int = 200_000,
    seed: int = 0,
    threshold: float = 0.05,
    align: Literal["none", "icp"] = "none",
    icp_max_distance: float = 0.05,
) -> dict:
    """NICE-SLAM reconstruction metrics of rec_mesh against gt_mesh (both metres, world frame).

    Returns acc_cm, comp_cm, chamfer_l1_cm, comp_ratio_pct, n_points, seed, T_align (4x4 list,
    applied to the reconstruction), icp info when align="icp", and a protocol string. Culling, if
    wanted, is done beforehand with `cull_mesh`, whose own protocol the caller records beside it.
    """
    if align not in ("none", "icp"):
        raise ValueError(f"align must be 'none' or 'icp', got {align!r}")
    if int(n_points) < 1:
        raise ValueError(f"n_points must be >= 1, got {n_points}")
    rec = sample_surface(_check_mesh("rec_mesh", rec_mesh), n_points, seed)
    gt = sample_surface(_check_mesh("gt_mesh", gt_mesh), n_points, seed + 1)
    T = np.eye(4)
    extra: dict = {}
    how = "no alignment"
    if align == "icp":
        # A rigid map of the mesh maps its uniform samples to uniform samples, so aligning the
        # samples equals aligning the mesh.
        T, extra = icp_align(rec, gt, max_distance=icp_max_distance)
        rec = rec @ T[:3, :3].T + T[:3, 3]
        how = f"reconstruction aligned to GT by point-to-point ICP (open3d, {icp_max_distance} m)"
        extra = {"icp": extra}
    out = point_metrics(rec, gt, threshold)
    out.update({"n_points": int(n_points), "seed": int(seed), "T_align": T.tolist(), **extra})
    out["protocol"] = (
        f"{n_points} points sampled uniformly on each mesh surface (trimesh, seed {seed} for the "
        f"reconstruction, {seed + 1} for GT); {how}; Acc = mean nearest-neighbour distance "
        "reconstruction -> GT, Comp = GT -> reconstruction (scipy cKDTree), cm; Comp. Ratio = % of "
        f"GT points within {threshold * 100:g} cm of the reconstruction; chamfer-L1 = (Acc + Comp) / 2"
    )
    return out


def _intrinsics(intr) -> tuple[float, float, float, float, int, int]:
    """(fx, fy, cx, cy, W, H) from an Intrinsics-like object or a 6-sequence."""
    if hasattr(intr, "fx"):
        vals = (intr.fx, intr.fy, intr.cx, intr.cy, intr.width, intr.height)
    else:
        vals = tuple(intr)
        if len(vals) != 6:
            raise ValueError(f"intrinsics: expected (fx, fy, cx, cy, W, H), got {len(vals)} values")
    fx, fy, cx, cy, w, h = vals
    if not (fx > 0 and fy > 0 and int(w) == w > 0 and int(h) == h > 0):
        raise ValueError(f"intrinsics: need fx, fy > 0 and integer W, H > 0, got {vals}")
    return float(fx), float(fy), float(cx), float(cy), int(w), int(h)


def observed_vertex_mask(
    vertices: np.ndarray,
    poses: np.ndarray,
    intrinsics,
    depths: Sequence[np.ndarray] | None = None,
    mode: Literal["frustum", "frustum_depth"] = "frustum",
    depth_margin: float = 0.05,
    stride: int = 1,
) -> np.ndarray:
    """(V,) bool: which vertices (V, 3) world metres at least one camera observed.

    poses: (N, 4, 4) camera-to-world, OpenCV axes (non-finite poses are skipped); intrinsics:
    (fx, fy, cx, cy, W, H) or an Intrinsics; depths: N (H, W) z-depth maps in metres, 0 = invalid,
    required for mode "frustum_depth". Every `stride`-th camera is used. A vertex is in a frustum
    if z > 0 and its projection lies on the image (pixel centres at integer coordinates, so
    -0.5 <= u < W - 0.5); the depth test reads the nearest pixel.
    """
    if mode not in ("frustum", "frustum_depth"):
        raise ValueError(f"mode must be 'frustum' or 'frustum_depth', got {mode!r}")
    if not isinstance(stride, (int, np.integer)) or stride < 1:
        raise ValueError(f"stride must be a positive integer, got {stride!r}")
    verts = _check_points("vertices", vertices)
    poses = np.asarray(poses, dtype=np.float64)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4):
        raise ValueError(f"poses: expected (N, 4, 4) camera-to-world, got shape {poses.shape}")
    fx, fy, cx, cy, w, h = _intrinsics(intrinsics)
    if mode == "frustum_depth":
        if depths is None or len(depths) != len(poses):
            got = "none" if depths is None else len(depths)
            raise ValueError(
                f"mode 'frustum_depth' needs one depth map per pose ({len(poses)}), got {got}"
            )
        if not depth_margin >= 0:
            raise ValueError(f"depth_margin must be >= 0 metres, got {depth_margin}")
    seen = np.zeros(len(verts), dtype=bool)
    for k in range(0, len(poses), stride):
        c2w = poses[k]
        if not np.isfinite(c2w).all():
            continue
        p = (verts - c2w[:3, 3]) @ c2w[:3, :3]  # R^T (x - t), row-vector form
        z = p[:, 2]
        front = z > 0
        zs = np.where(front, z, 1.0)
        u = fx * p[:, 0] / zs + cx
        v = fy * p[:, 1] / zs + cy
        ok = front & (u >= -0.5) & (u < w - 0.5) & (v >= -0.5) & (v < h - 0.5)
        if mode == "frustum_depth":
            depth = np.asarray(depths[k])
            if depth.shape != (h, w):
                raise ValueError(f"depths[{k}]: expected shape ({h}, {w}), got {depth.shape}")
            ui = np.clip(np.floor(u + 0.5), 0, w - 1).astype(np.int64)
            vi = np.clip(np.floor(v + 0.5), 0, h - 1).astype(np.int64)
            d = depth[vi, ui]
            ok &= (d > 0) & (z <= d + depth_margin)
        seen |= ok
    return seen


def cull_mesh(
    mesh: trimesh.Trimesh,
    poses: np.ndarray,
    intrinsics,
    depths: Sequence[np.ndarray] | None = None,
    mode: Literal["frustum", "frustum_depth"] = "frustum",
    depth_margin: float = 0.05,
    stride: int = 1,
) -> tuple[trimesh.Trimesh, dict]:
    """Keep the faces of `mesh` whose three vertices were all observed (see observed_vertex_mask).

    Returns the culled mesh (vertex attributes kept, unreferenced vertices dropped) and an info
    dict: faces_before, faces_kept, cameras_used, mode, depth_margin, stride, protocol.
    """
    mesh = _check_mesh("mesh", mesh)
    seen = observed_vertex_mask(
        mesh.vertices, poses, intrinsics, depths, mode, depth_margin, stride
    )
    keep = seen[mesh.faces].all(axis=1)
    if not keep.any():
        raise ValueError("cull_mesh: no face is observed by any camera; check poses and intrinsics")
    culled = mesh.copy()
    culled.update_faces(keep)
    culled.remove_unreferenced_vertices()
    poses = np.asarray(poses)
    used = int(np.isfinite(poses[::stride]).all(axis=(1, 2)).sum())
    test = (
        f" and not behind the observed depth by more than {depth_margin * 100:g} cm (invalid depth = "
        "unobserved)"
        if mode == "frustum_depth"
        else ""
    )
    return culled, {
        "faces_before": len(mesh.faces),
        "faces_kept": int(keep.sum()),
        "cameras_used": used,
        "mode": mode,
        "depth_margin": float(depth_margin),
        "stride": int(stride),
        "protocol": (
            f"culled to faces whose 3 vertices lie in the frustum (z > 0, on the image) of at least "
            f"one of {used} cameras (every {stride}-th pose){test}; kept {int(keep.sum())} of "
            f"{len(mesh.faces)} faces"
        ),
    }
