"""Trajectory metrics (ATE, RPE) and trajectory files, following the NICE-SLAM / TUM conventions.

Poses are camera-to-world (N, 4, 4) float64 numpy arrays, metres (docs/conventions.md, section 1).
A ground-truth pose with any non-finite entry marks a frame without ground truth (ScanNet stores
-inf there); such frames are skipped and counted, never silently used. A non-finite *estimated* pose
is a failed run and raises.

Everything is numpy so the figures can be compared line by line with `evo`
(tests/test_eval_trajectory.py does so on real trajectories).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Literal

import numpy as np
from scipy.spatial.transform import Rotation

__all__ = [
    "ate",
    "ate_time_offsets",
    "interpolate_poses",
    "read_matrices",
    "read_tum",
    "rpe",
    "umeyama_rigid",
    "write_matrices",
    "write_tum",
]


def _check_poses(name: str, poses: np.ndarray) -> np.ndarray:
    poses = np.asarray(poses, dtype=np.float64)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4):
        raise ValueError(
            f"{name}: expected (N, 4, 4) camera-to-world poses, got shape {poses.shape}"
        )
    return poses


def _check_pair(est: np.ndarray, gt: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Validated (est, gt, gt_valid (N,) bool)."""
    est = _check_poses("est", est)
    gt = _check_poses("gt", gt)
    if len(est) != len(gt):
        raise ValueError(
            f"est has {len(est)} poses but gt has {len(gt)}; they must pair frame by frame"
        )
    bad_est = np.flatnonzero(~np.isfinite(est).all(axis=(1, 2)))
    if bad_est.size:
        raise ValueError(
            f"est: non-finite pose at frame(s) {bad_est[:10].tolist()}; a diverged estimate is a "
            "failed run, not a frame to skip"
        )
    return est, gt, np.isfinite(gt).all(axis=(1, 2))


def _stats(e: np.ndarray, prefix: str, unit: str) -> dict:
    """evo's statistics (std is the population std) under keys like `trans_rmse_cm`."""
    return {
        f"{prefix}rmse_{unit}": float(np.sqrt(np.mean(e**2))),
        f"{prefix}mean_{unit}": float(np.mean(e)),
        f"{prefix}median_{unit}": float(np.median(e)),
        f"{prefix}std_{unit}": float(np.std(e)),
        f"{prefix}min_{unit}": float(np.min(e)),
        f"{prefix}max_{unit}": float(np.max(e)),
    }


def umeyama_rigid(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """Least-squares rigid transform (no scale) mapping src onto dst (Horn 1987 / Umeyama 1991).

    src, dst: (N, 3) corresponding points, metres, N >= 3.
    Returns T (4, 4) minimising sum ||R src_i + t - dst_i||^2 with det(R) = +1. For collinear
    points (a camera moving on a straight line) R is not unique, but every minimiser leaves the
    same residuals, so the ATE stays well defined (evo refuses this case; we return one minimiser).
    """
    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    if src.shape != dst.shape or src.ndim != 2 or src.shape[1] != 3 or len(src) < 3:
        raise ValueError(
            f"umeyama_rigid: expected two (N>=3, 3) arrays, got {src.shape} and {dst.shape}"
        )
    mu_s, mu_d = src.mean(0), dst.mean(0)
    cov = (dst - mu_d).T @ (src - mu_s) / len(src)
    U, _, Vt = np.linalg.svd(cov)
    # Reflection fix: the best orthogonal matrix may be a reflection; flip the weakest axis instead.
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2, 2] = -1.0
    T = np.eye(4)
    T[:3, :3] = U @ S @ Vt
    T[:3, 3] = mu_d - T[:3, :3] @ mu_s
    return T


def interpolate_poses(c2w: np.ndarray, t: np.ndarray, t_query: np.ndarray) -> np.ndarray:
    """Poses at other times: piecewise constant-velocity motion between consecutive poses.

    c2w: (N, 4, 4) camera-to-world, metres, at the strictly increasing times t: (N,) seconds;
    t_query: (M,) seconds. Returns (M, 4, 4): on the segment [t_k, t_k+1] the position moves linearly
    and the rotation turns at a constant rate about one axis (R_k exp(a log(R_k^T R_k+1)), a the
    fraction of the segment); before t_0 and after t_N-1 the first and last segment's motion is
    extrapolated. A query equal to a sample time gets that pose unchanged; with one pose every query
    gets it.
    """
    c2w = _check_poses("interpolate_poses: c2w", c2w)
    t = np.asarray(t, dtype=np.float64)
    t_query = np.asarray(t_query, dtype=np.float64)
    if t.shape != (len(c2w),) or t_query.ndim != 1:
        raise ValueError(
            f"interpolate_poses: expected t (N,) for {len(c2w)} poses and t_query (M,), "
            f"got {t.shape} and {t_query.shape}"
        )
    if not (np.isfinite(t).all() and np.isfinite(t_query).all()):
        raise ValueError("interpolate_poses: non-finite times")
    if np.any(np.diff(t) <= 0):
        raise ValueError("interpolate_poses: t must be strictly increasing")
    if len(c2w) < 2:
        return np.repeat(c2w, len(t_query), axis=0)
    k = np.clip(np.searchsorted(t, t_query, side="right") - 1, 0, len(t) - 2)
    a = (t_query - t[k]) / (t[k + 1] - t[k])
    R0, R1 = c2w[k, :3, :3], c2w[k + 1, :3, :3]
    turn = Rotation.from_matrix(np.einsum("nji,njk->nik", R0, R1)).as_rotvec()
    out = np.tile(np.eye(4), (len(t_query), 1, 1))
    out[:, :3, :3] = R0 @ Rotation.from_rotvec(turn * a[:, None]).as_matrix()
    out[:, :3, 3] = c2w[k, :3, 3] + a[:, None] * (c2w[k + 1, :3, 3] - c2w[k, :3, 3])
    j = np.clip(np.searchsorted(t, t_query), 0, len(t) - 1)
    exact = t[j] == t_query
    out[exact] = c2w[j[exact]]
    return out


def ate(est: np.ndarray, gt: np.ndarray, align: Literal["rigid", "none"] = "rigid") -> dict:
    """Absolute trajectory error on camera positions (NICE-SLAM / TUM protocol).

    est, gt: (N, 4, 4) camera-to-world, metres, paired by index; gt rows with non-finite entries are
    frames without ground truth and are skipped. align: "rigid" fits one rotation + translation
    (no scale) of the estimated positions onto the GT positions over the frames used; "none" compares
    raw positions. Returns rmse/mean/median/std/min/max in cm, n_frames_used, n_frames_skipped, the
    alignment T_align (4x4 list, applied to est) and a protocol string.
    """
    if align not in ("rigid", "none"):
        raise ValueError(f"ate: align must be 'rigid' or 'none', got {align!r}")
    est, gt, valid = _check_pair(est, gt)
    n_used = int(valid.sum())
    need = 3 if align == "rigid" else 1
    if n_used < need:
        raise ValueError(
            f"ate: {n_used} frames have finite GT; align={align!r} needs at least {need}"
        )
    p_est = est[valid, :3, 3]
    p_gt = gt[valid, :3, 3]
    T = umeyama_rigid(p_est, p_gt) if align == "rigid" else np.eye(4)
    sv = np.linalg.svd(p_gt - p_gt.mean(0), compute_uv=False)
    collinear = align == "rigid" and sv[1] <= 1e-9 * max(sv[0], 1e-300)
    err = np.linalg.norm(p_est @ T[:3, :3].T + T[:3, 3] - p_gt, axis=1)
    how = (
        "rigid Horn/Umeyama alignment (rotation + translation, no scale) of the estimated positions "
        "onto GT, fitted on the frames used"
        if align == "rigid"
        else "no alignment"
    )
    if collinear:
        how += " (GT positions collinear: rotation about the line undetermined, errors are not)"
    return {
        **_stats(err * 100.0, "", "cm"),
        "n_frames_used": n_used,
        "n_frames_skipped": int(len(gt) - n_used),
        "T_align": T.tolist(),
        "protocol": (
            f"ATE on camera positions, {how}; {n_used} of {len(gt)} frames used "
            f"({len(gt) - n_used} skipped: non-finite GT pose); Euclidean position error in cm"
        ),
    }


def ate_time_offsets(
    est_t: np.ndarray,
    est: np.ndarray,
    gt_t: np.ndarray,
    gt: np.ndarray,
    offsets: np.ndarray,
) -> list[dict]:
    """The ATE with the estimate's timestamps shifted: a diagnostic of timing, not a metric.

    est_t: (N,) seconds, est: (N, 4, 4) camera-to-world metres; gt_t: (M,) seconds strictly
    increasing, gt: (M, 4, 4) the full-rate ground truth (rows with non-finite entries are
    dropped); offsets: (K,) seconds. For each offset dt the ground truth is interpolated at
    est_t + dt (interpolate_poses) and scored with `ate` (rigid alignment). A frame whose shifted
    time falls outside the ground truth's time span is skipped (no extrapolation), so every offset
    is scored on the frames it covers. If one offset scores far better than 0 for trackers that
    share nothing (a neural map, frame-to-frame ICP, Open3D), the images' timestamps and the
    ground truth's disagree by that much, and no tracker can score below that floor at 0.
    Returns per offset {"offset_s", "rmse_cm", "n_frames_used"}.
    """
    est, gt = _check_poses("est", est), _check_poses("gt", gt)
    est_t, gt_t = np.asarray(est_t, dtype=np.float64), np.asarray(gt_t, dtype=np.float64)
    if est_t.shape != (len(est),) or gt_t.shape != (len(gt),):
        raise ValueError(
            f"ate_time_offsets: {est_t.shape} est times for {len(est)} poses, "
            f"{gt_t.shape} gt times for {len(gt)} poses"
        )
    keep = np.isfinite(gt).all(axis=(1, 2))
    gt_t, gt = gt_t[keep], gt[keep]
    out = []
    for dt in np.asarray(offsets, dtype=np.float64):
        t = est_t + dt
        query = (gt_t[0] <= t) & (t <= gt_t[-1])
        ref = np.full_like(est, np.nan)
        ref[query] = interpolate_poses(gt, gt_t, t[query])
        res = ate(est, ref)
        used = res["n_frames_used"]
        out.append({"offset_s": float(dt), "rmse_cm": res["rmse_cm"], "n_frames_used": used})
    return out


def _rotation_angle(R: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotations -> (...,) angles in radians, accurate near 0 and near pi."""
    vee = np.stack(
        [R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1
    )
    # atan2 keeps full precision where arccos((tr - 1) / 2) loses it (small angles).
    return np.arctan2(np.linalg.norm(vee, axis=-1) / 2, (np.trace(R, axis1=-2, axis2=-1) - 1) / 2)


def _inv(T: np.ndarray) -> np.ndarray:
    out = np.zeros_like(T)
    Rt = np.swapaxes(T[..., :3, :3], -1, -2)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -(Rt @ T[..., :3, 3:])[..., 0]
    out[..., 3, 3] = 1.0
    return out


def rpe(est: np.ndarray, gt: np.ndarray, delta: int = 1) -> dict:
    """Relative pose error over frame pairs (i, i + delta) for every i (evo's RPE, all pairs).

    est, gt: (N, 4, 4) camera-to-world, metres, paired by index. Per pair the error pose is
    E = (Q_i^-1 Q_j)^-1 (P_i^-1 P_j) with Q = gt, P = est (TUM RGB-D benchmark / evo definition);
    no alignment is needed since E is invariant to a rigid transform of either trajectory.
    Pairs touching a frame with non-finite GT are skipped and counted.
    Returns trans_{rmse,mean,median,std,min,max}_cm, rot_{...}_deg, n_pairs_used,
    n_pairs_skipped, delta and a protocol string.
    """
    if not isinstance(delta, (int, np.integer)) or delta < 1:
        raise ValueError(f"rpe: delta must be a positive integer number of frames, got {delta!r}")
    est, gt, valid = _check_pair(est, gt)
    n = len(gt)
    i = np.arange(max(n - delta, 0))
    j = i + delta
    ok = valid[i] & valid[j]
    i, j = i[ok], j[ok]
    if len(i) == 0:
        raise ValueError(
            f"rpe: no frame pair at delta {delta} has finite GT at both ends (N = {n})"
        )
    E = _inv(_inv(gt[i]) @ gt[j]) @ (_inv(est[i]) @ est[j])
    out = {
        **_stats(np.linalg.norm(E[:, :3, 3], axis=1) * 100.0, "trans_", "cm"),
        **_stats(np.degrees(_rotation_angle(E[:, :3, :3])), "rot_", "deg"),
    }
    n_pairs = max(n - delta, 0)
    out.update(
        {
            "n_pairs_used": len(i),
            "n_pairs_skipped": int(n_pairs - len(i)),
            "delta": int(delta),
            "protocol": (
                f"RPE over all frame pairs (i, i+{delta}), error pose (Q_i^-1 Q_j)^-1 (P_i^-1 P_j) "
                f"as evo / TUM RGB-D; {len(i)} of {n_pairs} pairs used ({n_pairs - len(i)} skipped: "
                "non-finite GT pose); translation norm in cm, rotation angle in degrees"
            ),
        }
    )
    return out


def _numbers(path: Path, lineno: int, line: str, count: int) -> np.ndarray:
    try:
        vals = np.array([float(x) for x in line.split()], dtype=np.float64)
    except ValueError:
        raise ValueError(f"{path}:{lineno}: expected {count} numbers, got {line!r}") from None
    if len(vals) != count:
        raise ValueError(f"{path}:{lineno}: expected {count} numbers, got {len(vals)}: {line!r}")
    return vals


def _data_lines(path: Path):
    with open(path) as f:
        for lineno, raw in enumerate(f, start=1):
            line = raw.strip()
            if line and not line.startswith("#"):
                yield lineno, line


def read_tum(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Read a TUM trajectory: lines `timestamp tx ty tz qx qy qz qw` ('#' comments skipped).

    Returns timestamps (N,) seconds and c2w (N, 4, 4). A line with a non-finite value gives an
    all-NaN pose (a frame without a pose); a zero quaternion raises, naming file and line.
    """
    path = Path(path)
    stamps, poses = [], []
    for lineno, line in _data_lines(path):
        v = _numbers(path, lineno, line, 8)
        T = np.full((4, 4), np.nan)
        if np.isfinite(v).all():
            q = v[4:8]
            if np.linalg.norm(q) < 1e-6:
                raise ValueError(f"{path}:{lineno}: quaternion (qx qy qz qw) has zero norm")
            T = np.eye(4)
            T[:3, :3] = Rotation.from_quat(q).as_matrix()
            T[:3, 3] = v[1:4]
        stamps.append(v[0])
        poses.append(T)
    if not poses:
        raise ValueError(f"{path}: no trajectory lines")
    return np.array(stamps), np.stack(poses)


def write_tum(path: str | Path, timestamps: Sequence[float] | np.ndarray, c2w: np.ndarray) -> None:
    """Write a TUM trajectory (`timestamp tx ty tz qx qy qz qw`, scalar-last unit quaternion).

    timestamps: (N,) seconds; c2w: (N, 4, 4) camera-to-world with finite entries.
    """
    c2w = _check_poses(str(path), c2w)
    stamps = np.asarray(timestamps, dtype=np.float64)
    if stamps.shape != (len(c2w),):
        raise ValueError(f"{path}: {stamps.shape} timestamps for {len(c2w)} poses")
    bad = np.flatnonzero(~np.isfinite(c2w).all(axis=(1, 2)))
    if bad.size:
        raise ValueError(f"{path}: cannot write non-finite pose(s) at frame(s) {bad[:10].tolist()}")
    quats = Rotation.from_matrix(c2w[:, :3, :3]).as_quat()
    rows = np.concatenate([stamps[:, None], c2w[:, :3, 3], quats], axis=1)
    np.savetxt(path, rows, fmt=["%.6f"] + ["%.12f"] * 7, header="timestamp tx ty tz qx qy qz qw")


def read_matrices(path: str | Path) -> np.ndarray:
    """Read one 4x4 camera-to-world matrix per line (16 numbers, row-major; Replica/NICE-SLAM traj.txt).

    Returns (N, 4, 4) float64. Non-finite entries are kept (frames without a pose, as ScanNet's
    -inf); a finite last row other than (0 0 0 1) raises, naming file and line.
    """
    path = Path(path)
    poses = []
    for lineno, line in _data_lines(path):
        T = _numbers(path, lineno, line, 16).reshape(4, 4)
        if np.isfinite(T).all() and not np.allclose(T[3], [0, 0, 0, 1], atol=1e-6):
            raise ValueError(
                f"{path}:{lineno}: last row of the pose is {T[3].tolist()}, not 0 0 0 1"
            )
        poses.append(T)
    if not poses:
        raise ValueError(f"{path}: no pose lines")
    return np.stack(poses)


def write_matrices(path: str | Path, c2w: np.ndarray) -> None:
    """Write (N, 4, 4) camera-to-world poses, one row-major 4x4 per line (16 numbers)."""
    c2w = _check_poses(str(path), c2w)
    np.savetxt(path, c2w.reshape(len(c2w), 16), fmt="%.12e")
