"""ATE / RPE against evo on real trajectories, closed-form cases, and trajectory file round trips."""

from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation, Slerp

from neuv_slam.metrics.trajectory import (
    ate,
    ate_time_offsets,
    interpolate_poses,
    read_matrices,
    read_tum,
    rpe,
    umeyama_rigid,
    write_matrices,
    write_tum,
)

evo_metrics = pytest.importorskip("evo.core.metrics", reason="evo is a test dependency")
from evo.core.trajectory import PosePath3D  # noqa: E402
from evo.tools import file_interface  # noqa: E402

DATA = Path(__file__).resolve().parents[1] / ".." / "shared" / "data"
TUM_GT = DATA / "tum_fr1_xyz_first150" / "groundtruth.txt"
REPLICA_GT = DATA / "replica_room0_first20" / "traj.txt"


def _real_gt(name: str) -> np.ndarray:
    path = TUM_GT if name == "tum" else REPLICA_GT
    if not path.exists():
        pytest.skip(f"real data not found at {path}")
    return read_tum(path)[1] if name == "tum" else read_matrices(path)


def _rigid(rotvec, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
    T[:3, 3] = t
    return T


def _drifted(gt: np.ndarray, seed: int) -> np.ndarray:
    """An estimate as a SLAM system makes it: a random-walk drift, then an arbitrary world frame."""
    rng = np.random.default_rng(seed)
    steps = rng.normal(size=(len(gt), 6)) * np.array([2e-3] * 3 + [2e-3] * 3)
    walk = np.cumsum(steps, axis=0)
    drift = np.stack([_rigid(w[3:], w[:3]) for w in walk])
    world = _rigid([0.3, -0.2, 1.1], [1.0, -2.0, 0.5])
    return world @ gt @ drift


def _evo_ape(est, gt, align: bool) -> dict:
    ref = PosePath3D(poses_se3=list(gt))
    traj = PosePath3D(poses_se3=list(est))
    if align:
        traj.align(ref, correct_scale=False)
    m = evo_metrics.APE(evo_metrics.PoseRelation.translation_part)
    m.process_data((ref, traj))
    return m.get_all_statistics()


def _evo_rpe(est, gt, delta: int, relation) -> dict:
    m = evo_metrics.RPE(relation, delta=delta, delta_unit=evo_metrics.Unit.frames, all_pairs=True)
    m.process_data((PosePath3D(poses_se3=list(gt)), PosePath3D(poses_se3=list(est))))
    return m.get_all_statistics()


def _assert_stats(ours: dict, theirs: dict, prefix: str, unit: str, factor: float) -> None:
    for key in ("rmse", "mean", "median", "std", "min", "max"):
        assert ours[f"{prefix}{key}_{unit}"] == pytest.approx(theirs[key] * factor, abs=1e-6), key


@pytest.mark.parametrize("name", ["tum", "replica"])
@pytest.mark.parametrize("align", ["rigid", "none"])
def test_ate_matches_evo_on_real_trajectories(name, align):
    gt = _real_gt(name)
    est = _drifted(gt, seed=1)
    ours = ate(est, gt, align=align)
    _assert_stats(ours, _evo_ape(est, gt, align == "rigid"), "", "cm", 100.0)
    assert ours["n_frames_used"] == len(gt) and ours["n_frames_skipped"] == 0
    assert ours["rmse_cm"] > 0.1  # the drift is real, not a vacuous comparison


@pytest.mark.parametrize("name", ["tum", "replica"])
@pytest.mark.parametrize("delta", [1, 5])
def test_rpe_matches_evo_on_real_trajectories(name, delta):
    gt = _real_gt(name)
    est = _drifted(gt, seed=2)
    ours = rpe(est, gt, delta=delta)
    PR = evo_metrics.PoseRelation
    _assert_stats(ours, _evo_rpe(est, gt, delta, PR.translation_part), "trans_", "cm", 100.0)
    _assert_stats(ours, _evo_rpe(est, gt, delta, PR.rotation_angle_deg), "rot_", "deg", 1.0)
    assert ours["n_pairs_used"] == len(gt) - delta


def test_ate_skips_non_finite_gt_like_evo_on_the_rest():
    gt = _real_gt("tum")
    est = _drifted(gt, seed=3)
    holes = gt.copy()
    missing = [0, 7, 8, 100, len(gt) - 1]
    holes[missing[:3]] = np.nan
    holes[missing[3:], 0, 3] = -np.inf  # ScanNet's marker: one bad entry is enough
    keep = np.setdiff1d(np.arange(len(gt)), missing)
    ours = ate(est, holes)
    assert ours["n_frames_skipped"] == len(missing) and ours["n_frames_used"] == len(keep)
    _assert_stats(ours, _evo_ape(est[keep], gt[keep], True), "", "cm", 100.0)
    assert f"{len(keep)} of {len(gt)} frames used" in ours["protocol"]


def test_rpe_skips_pairs_touching_missing_gt_against_slow_loop():
    gt = _real_gt("replica")
    est = _drifted(gt, seed=4)
    gt = gt.copy()
    gt[[3, 11]] = np.nan
    delta = 2
    trans, rot = [], []
    for i in range(len(gt) - delta):  # slow twin: one pair at a time with a general inverse
        Q, P = gt[i], est[i]
        Qj, Pj = gt[i + delta], est[i + delta]
        if not (np.isfinite(Q).all() and np.isfinite(Qj).all()):
            continue
        E = np.linalg.inv(np.linalg.inv(Q) @ Qj) @ np.linalg.inv(P) @ Pj
        trans.append(np.linalg.norm(E[:3, 3]) * 100)
        rot.append(np.degrees(Rotation.from_matrix(E[:3, :3]).magnitude()))
    ours = rpe(est, gt, delta=delta)
    assert ours["n_pairs_used"] == len(trans) == len(gt) - delta - 4
    assert ours["n_pairs_skipped"] == 4
    assert ours["trans_rmse_cm"] == pytest.approx(np.sqrt(np.mean(np.square(trans))), abs=1e-9)
    assert ours["rot_mean_deg"] == pytest.approx(np.mean(rot), abs=1e-9)
    assert ours["rot_max_deg"] == pytest.approx(np.max(rot), abs=1e-9)


def test_ate_exact_on_a_constant_offset():
    gt = _real_gt("replica")
    est = gt.copy()
    est[:, :3, 3] += [0.03, -0.04, 0.0]  # 5 cm everywhere
    raw = ate(est, gt, align="none")
    for key in ("rmse_cm", "mean_cm", "median_cm", "min_cm", "max_cm"):
        assert raw[key] == pytest.approx(5.0, abs=1e-9)
    assert raw["std_cm"] == pytest.approx(0.0, abs=1e-9)
    assert ate(est, gt, align="rigid")["rmse_cm"] == pytest.approx(0.0, abs=1e-9)


def test_ate_invariant_to_a_rigid_transform_of_the_estimate():
    gt = _real_gt("tum")
    est = _drifted(gt, seed=5)
    moved = _rigid([-1.0, 0.5, 2.5], [10.0, -3.0, 7.0]) @ est
    a, b = ate(est, gt), ate(moved, gt)
    for key in ("rmse_cm", "mean_cm", "median_cm", "std_cm", "max_cm"):
        assert a[key] == pytest.approx(b[key], abs=1e-8)
    assert rpe(est, gt, 3)["trans_rmse_cm"] == pytest.approx(rpe(moved, gt, 3)["trans_rmse_cm"])


def test_ate_on_a_straight_line_trajectory():
    # A camera sliding along x (like the built-in scene): the alignment's rotation about the line
    # is free, but the errors are not. Noise along the line leaves its centred RMS after alignment.
    gt = np.tile(np.eye(4), (30, 1, 1))
    gt[:, 0, 3] = 0.05 * np.arange(30)
    noise = np.random.default_rng(7).normal(scale=0.01, size=30)
    est = _rigid([0.2, 0.4, -0.3], [1.0, 2.0, 3.0]) @ gt
    assert ate(est, gt)["rmse_cm"] == pytest.approx(0.0, abs=1e-9)
    est = gt.copy()
    est[:, 0, 3] += noise
    out = ate(_rigid([0.2, 0.4, -0.3], [1.0, 2.0, 3.0]) @ est, gt)
    assert out["rmse_cm"] == pytest.approx(100 * np.std(noise), rel=1e-9)
    assert "collinear" in out["protocol"]
    assert "collinear" not in ate(_drifted(_real_gt("replica"), 0), _real_gt("replica"))["protocol"]


@pytest.mark.parametrize("mirror", [False, True])
def test_umeyama_against_scipy_kabsch(mirror):
    rng = np.random.default_rng(6)
    src = rng.normal(size=(30, 3)) * [1.0, 0.5, 0.2]
    T_true = _rigid([0.4, -1.2, 0.7], [0.5, 1.0, -2.0])
    dst = src @ T_true[:3, :3].T + T_true[:3, 3] + rng.normal(size=src.shape) * 0.01
    if mirror:  # the best orthogonal fit is a reflection: the fix must return a rotation anyway
        dst = dst * [1, 1, -1]
    T = umeyama_rigid(src, dst)
    R_ref, _ = Rotation.align_vectors(dst - dst.mean(0), src - src.mean(0))
    assert np.linalg.det(T[:3, :3]) == pytest.approx(1.0)
    np.testing.assert_allclose(T[:3, :3], R_ref.as_matrix(), atol=1e-9)
    np.testing.assert_allclose(T[:3, 3], dst.mean(0) - R_ref.as_matrix() @ src.mean(0), atol=1e-9)


def test_bad_inputs_raise():
    gt = _real_gt("replica")
    with pytest.raises(ValueError, match="pair frame by frame"):
        ate(gt[:5], gt)
    est = gt.copy()
    est[4, 1, 1] = np.nan
    with pytest.raises(ValueError, match=r"est: non-finite pose at frame\(s\) \[4\]"):
        ate(est, gt)
    with pytest.raises(ValueError, match="needs at least 3"):
        ate(gt, np.full_like(gt, np.nan))
    with pytest.raises(ValueError, match="align must be"):
        ate(gt, gt, align="sim3")
    with pytest.raises(ValueError, match="delta"):
        rpe(gt, gt, delta=0)


def test_read_tum_matches_evo_and_round_trips(tmp_path):
    if not TUM_GT.exists():
        pytest.skip(f"real data not found at {TUM_GT}")
    stamps, c2w = read_tum(TUM_GT)
    ref = file_interface.read_tum_trajectory_file(str(TUM_GT))
    np.testing.assert_array_equal(stamps, ref.timestamps)
    np.testing.assert_allclose(c2w, np.stack(ref.poses_se3), atol=1e-12)
    out = tmp_path / "est.txt"
    write_tum(out, stamps, c2w)
    stamps2, c2w2 = read_tum(out)
    np.testing.assert_allclose(stamps2, stamps, atol=1e-6)
    np.testing.assert_allclose(c2w2, c2w, atol=1e-10)


def test_matrices_round_trip_and_keep_missing_rows(tmp_path):
    gt = _real_gt("replica")
    np.testing.assert_array_equal(gt, np.loadtxt(REPLICA_GT).reshape(-1, 4, 4))
    poses = gt.copy()
    poses[2] = -np.inf
    out = tmp_path / "traj.txt"
    write_matrices(out, poses)
    back = read_matrices(out)
    np.testing.assert_allclose(back[[0, 1, 3]], gt[[0, 1, 3]], rtol=1e-11, atol=1e-12)
    assert np.isneginf(back[2]).all()
    assert ate(gt, back)["n_frames_skipped"] == 1


def test_file_errors_name_file_and_line(tmp_path):
    bad = tmp_path / "bad_tum.txt"
    bad.write_text("# header\n0.0 1 2 3 0 0 0 1\n1.0 1 2 3 0 0 1\n")
    with pytest.raises(ValueError, match=r"bad_tum\.txt:3: expected 8 numbers, got 7"):
        read_tum(bad)
    bad.write_text("0.0 1 2 3 0 0 0 0\n")
    with pytest.raises(ValueError, match=r"bad_tum\.txt:1: quaternion"):
        read_tum(bad)
    mat = tmp_path / "bad_traj.txt"
    mat.write_text(" ".join(["1"] * 16) + "\n" + "1 0 0 x" + " 0" * 12 + "\n")
    with pytest.raises(ValueError, match=r"bad_traj\.txt:1: last row"):
        read_matrices(mat)
    mat.write_text(" ".join(map(str, np.eye(4).ravel())) + "\n1 0 0 x" + " 0" * 12 + "\n")
    with pytest.raises(ValueError, match=r"bad_traj\.txt:2: expected 16 numbers"):
        read_matrices(mat)
    with pytest.raises(ValueError, match="cannot write non-finite"):
        write_tum(tmp_path / "x.txt", [0.0], np.full((1, 4, 4), np.nan))


def test_eval_package_all_names_import():
    import importlib

    eval_pkg = importlib.import_module("neuv_slam.metrics")
    assert len(eval_pkg.__all__) == len(set(eval_pkg.__all__))
    for name in eval_pkg.__all__:
        assert getattr(eval_pkg, name) is not None, name
    for fn in ("ate", "rpe", "reconstruction_metrics", "cull_mesh", "psnr", "ssim", "lpips"):
        assert fn in eval_pkg.__all__


def _screw(t: np.ndarray) -> np.ndarray:
    """Constant angular velocity (body frame) and constant linear velocity, from a tilted start."""
    R0 = Rotation.from_rotvec([0.3, -0.2, 1.0])
    w, v, p0 = np.array([0.4, -1.1, 0.7]), np.array([0.25, -0.1, 0.05]), np.array([1.0, 2.0, 0.5])
    out = np.tile(np.eye(4), (len(t), 1, 1))
    out[:, :3, :3] = (R0 * Rotation.from_rotvec(t[:, None] * w)).as_matrix()
    out[:, :3, 3] = p0 + t[:, None] * v
    return out


def test_interpolate_poses_reproduces_constant_velocity_motion_inside_and_beyond():
    rng = np.random.default_rng(0)
    t = np.cumsum(rng.uniform(0.02, 0.05, 30))
    query = np.concatenate(
        [rng.uniform(t[0] - 0.03, t[-1] + 0.03, 200), [t[0] - 0.02, t[-1] + 0.02]]
    )
    np.testing.assert_allclose(interpolate_poses(_screw(t), t, query), _screw(query), atol=1e-12)


def test_interpolate_poses_matches_slerp_loop_on_random_poses():
    rng = np.random.default_rng(1)
    t = np.cumsum(rng.uniform(0.01, 0.1, 12))
    poses = np.stack([_rigid(rng.normal(size=3) * 0.4, rng.normal(size=3)) for _ in t])
    query = rng.uniform(t[0], t[-1], 50)
    got = interpolate_poses(poses, t, query)
    for q, T in zip(query, got, strict=True):
        k = min(int(np.searchsorted(t, q, side="right")) - 1, len(t) - 2)
        ref_R = Slerp(t[k : k + 2], Rotation.from_matrix(poses[k : k + 2, :3, :3]))(q).as_matrix()
        ref_p = [np.interp(q, t[k : k + 2], poses[k : k + 2, :3, 3][:, c]) for c in range(3)]
        np.testing.assert_allclose(T[:3, :3], ref_R, atol=1e-12)
        np.testing.assert_allclose(T[:3, 3], ref_p, atol=1e-12)
        np.testing.assert_array_equal(T[3], [0, 0, 0, 1])


def test_interpolate_poses_keeps_samples_and_handles_one_pose():
    t = np.array([0.0, 0.1, 0.3])
    poses = _screw(t) @ _rigid([0.0, 0.5, 0.0], [0.0, 0.0, 0.1])  # any poses
    np.testing.assert_array_equal(interpolate_poses(poses, t, t[::-1]), poses[::-1])
    np.testing.assert_array_equal(interpolate_poses(poses[:1], t[:1], [5.0, -1.0]), poses[[0, 0]])
    assert interpolate_poses(poses, t, np.zeros(0)).shape == (0, 4, 4)
    with pytest.raises(ValueError, match="strictly increasing"):
        interpolate_poses(poses, np.array([0.0, 0.3, 0.3]), t)
    with pytest.raises(ValueError, match=r"expected t \(N,\)"):
        interpolate_poses(poses, t[:2], t)
    with pytest.raises(ValueError, match="non-finite"):
        interpolate_poses(poses, t, [np.nan])


def _curve(t: np.ndarray) -> np.ndarray:
    """A curved hand-held path: a time shift of it is no rigid motion (as it is of a screw)."""
    out = np.tile(np.eye(4), (len(t), 1, 1))
    rotvec = np.stack([0.2 * np.sin(t), 0.1 * t, 0.3 * np.cos(2 * t)], axis=1)
    out[:, :3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
    out[:, :3, 3] = np.stack([0.3 * np.sin(2 * t), 0.2 * np.cos(3 * t), 0.1 * t], axis=1)
    return out


def test_ate_time_offsets_finds_a_known_lag_against_the_closed_form():
    # Images taken 30 ms before their timestamps, tracked perfectly, in another world frame.
    gt_t = np.arange(0.0, 2.0, 0.01)
    gt = _curve(gt_t)
    gt[57] = np.nan  # a mocap dropout: dropped, not interpolated through
    est_t = np.arange(0.02, 2.0, 1 / 30)  # the last frames fall beyond the GT when shifted later
    est = _rigid([0.2, 0.1, -0.4], [0.3, 0.0, 1.0]) @ _curve(est_t - 0.03)
    offsets = np.round(np.arange(-5, 6) * 0.01, 2)
    rows = ate_time_offsets(est_t, est, gt_t, gt, offsets)
    for dt, row in zip(offsets, rows, strict=True):
        inside = (est_t + dt >= gt_t[0]) & (est_t + dt <= gt_t[-1])
        ref = np.full_like(est, np.nan)
        ref[inside] = _curve(est_t[inside] + dt)  # the motion itself, not its 100 Hz samples
        expected = ate(est, ref)
        assert row["offset_s"] == dt
        assert row["n_frames_used"] == expected["n_frames_used"] == inside.sum()
        # linear interpolation of the samples: h^2 / 8 |p''| <= 2e-3 cm
        assert row["rmse_cm"] == pytest.approx(expected["rmse_cm"], abs=5e-3)
    best = min(rows, key=lambda r: r["rmse_cm"])
    assert best["offset_s"] == -0.03 and best["rmse_cm"] < 5e-3
    assert min(rows[1]["rmse_cm"], rows[3]["rmse_cm"]) > 0.2  # 10 ms off: millimetres
    with pytest.raises(ValueError, match="est times"):
        ate_time_offsets(est_t[:-1], est, gt_t, gt, offsets)


def test_time_offset_script_on_the_real_ground_truth(tmp_path, capsys):
    import importlib.util

    if not TUM_GT.exists():
        pytest.skip(f"real data not found at {TUM_GT}")
    gt_t, gt = read_tum(TUM_GT)
    spec = importlib.util.spec_from_file_location(
        "time_offset", Path(__file__).resolve().parents[1] / "scripts/time_offset.py"
    )
    script = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(script)
    stamps = gt_t[50:450:3] + 0.004  # between the mocap samples, as image timestamps are
    run = tmp_path / "run"
    run.mkdir()
    write_tum(run / "traj_est.tum", stamps, interpolate_poses(gt, gt_t, stamps - 0.02))
    assert script.main([str(TUM_GT), str(run), "--max", "0.04", "--step", "0.01"]) == 0
    out = capsys.readouterr().out
    assert "best -20 ms: 0.000 cm (134 frames)" in out
    assert script.main([str(TUM_GT), str(tmp_path / "missing")]) == 2
    assert "no such trajectory" in capsys.readouterr().err
