"""Sequential SLAM on 30 low-resolution frames of the synthetic scene (issue 4).

ATE RMSE under 2 cm; a second run with the same seed gives the same trajectory and map bit for bit;
a run stopped by SIGINT leaves a checkpoint and outputs, and `--resume` from it ends in exactly the
state of the uninterrupted run.
"""

from __future__ import annotations

import json
import signal

import numpy as np
import pytest
import slam_fixtures as sf
import torch

from neuv_slam.metrics.trajectory import read_tum
from neuv_slam.runs.folder import is_complete


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return sf.scene_cache(tmp_path_factory)


@pytest.fixture(scope="module")
def reference(tmp_path_factory, cache):
    return sf.sequential_run(tmp_path_factory, cache)


def _assert_same_end_state(run_dir, ref_dir) -> None:
    """Same poses, keyframes and map, bit for bit."""
    a, b = sf.final_state(run_dir), sf.final_state(ref_dir)
    assert a["frames_done"] == b["frames_done"] == sf.N_FRAMES
    np.testing.assert_array_equal(np.stack(a["traj"]["c2w"]), np.stack(b["traj"]["c2w"]))
    assert [k["index"] for k in a["mapper"]["keyframes"]] == [
        k["index"] for k in b["mapper"]["keyframes"]
    ]
    for part in ("hmv", "field"):
        for key, value in b["nmap"][part].items():
            if isinstance(value, torch.Tensor):
                assert torch.equal(a["nmap"][part][key], value), (part, key)


@pytest.mark.slow
def test_sequential_ate_under_2cm(reference):
    _, metrics = reference
    assert metrics["complete"] is True and metrics["frames"] == sf.N_FRAMES
    print(f"sequential ATE RMSE {metrics['ate']['rmse_cm']:.2f} cm")
    assert metrics["ate"]["rmse_cm"] < 2.0


@pytest.mark.slow
def test_same_seed_gives_identical_run(tmp_path_factory, cache, reference):
    """The CLI run (same config and seed, one thread) repeats the in-process run exactly."""
    run_dir = sf.cli_run(tmp_path_factory, cache)
    _assert_same_end_state(run_dir, reference[0])


@pytest.mark.slow
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_a_signal_leaves_checkpoint_and_resume_completes_identically(
    tmp_path, cache, reference, sig
):
    out = tmp_path / "run"
    env = sf.cli_env()
    proc = sf.start_cli(sf.cli_args(cache, out), env, tmp_path / "first")
    sf.wait_for_log(out / "log.txt", r"^.* frame 8: ", proc, timeout=120)
    proc.send_signal(sig)
    code, err = sf.finish(proc, tmp_path / "first", timeout=60)
    assert code == 130, err
    assert f"interrupted: interrupted ({sig.name})" in err and "Traceback" not in err
    metrics = json.loads((out / "metrics.json").read_text())
    done = sf.final_state(out)["frames_done"]
    assert 9 <= done < sf.N_FRAMES, "the run went on long after SIGINT"
    assert metrics["complete"] is False and metrics["frames"] == done and not is_complete(out)
    stamps, _ = read_tum(out / "traj_est.tum")
    assert len(stamps) == done and (out / "mesh.ply").stat().st_size > 0
    if sig == signal.SIGTERM:
        return  # both signals set the same flag (runs.signals): one resume suffices

    code, err = sf.run_cli(["--resume", str(out)], env, tmp_path / "resume", timeout=180)
    assert code == 0, err
    assert is_complete(out)
    stamps, _ = read_tum(out / "traj_est.tum")
    assert len(stamps) == sf.N_FRAMES
    _assert_same_end_state(out, reference[0])


def test_record_books_a_frame_as_process_does(cache):
    """SlamSystem.record, which the two-process mapper calls per frame: the last two poses shift,
    the trajectory, the tracking times and the frame count grow, and the checkpoint state carries
    them."""
    from neuv_slam.datasets import make_dataset
    from neuv_slam.slam.system import SlamSystem

    cfg = sf.slam_config(cache)
    ds = make_dataset(cfg.data)
    system = SlamSystem(cfg, "cpu")
    assert system.last_pose is None and system.prev_pose is None
    poses = [torch.eye(4), torch.eye(4) + 0.01]
    for i, c2w in enumerate(poses):
        system.record(ds[i], c2w.requires_grad_(True), [float(i)])
    assert system.frames_done == 2 and system.traj.indices == [0, 1]
    assert system.tracking_ms == [0.0, 1.0]
    assert torch.equal(system.last_pose, poses[1]) and not system.last_pose.requires_grad
    assert torch.equal(system.prev_pose, poses[0])
    np.testing.assert_array_equal(system.traj.c2w[1], poses[1].detach().double().numpy())
    np.testing.assert_array_equal(system.traj.gt[0], ds[0].c2w_gt)
    state = system.state_dict()
    assert state["last"] is system.last_pose and state["prev"] is system.prev_pose
    assert state["frames_done"] == 2


def test_the_two_process_split_runs_the_same_algorithm(cache):
    """The per-frame algorithm is written once: a tracker system (track + advance, against the
    mapper's published map) and a mapper system (map + record), as the two processes run them,
    give process()'s trajectory bit for bit when the mapper does not refine the tracked pose (the
    only thing the tracker process cannot see in time) and the tracker waits for every map."""
    from neuv_slam.datasets import make_dataset
    from neuv_slam.slam.system import SlamSystem

    cfg = sf.slam_config(
        cache,
        "mapping.refine_poses=false",
        "tracking.iters=3",
        "mapping.iters=2",
        "mapping.first_iters=5",
        "mapping.every=2",
    )
    ds = make_dataset(cfg.data)
    whole = SlamSystem(cfg, "cpu")
    for i in range(4):
        whole.process(ds[i])
    mapper, tracker = SlamSystem(cfg, "cpu"), SlamSystem(cfg, "cpu")
    mapper.process(ds[0])
    tracker.start_from(mapper.motion_state())
    for i in range(1, 4):
        tracker.nmap.load_state_dict(mapper.nmap.state_dict())
        fd = tracker.to_device(ds[i])
        res = tracker.track(fd)
        tracker.advance(res.c2w)
        c2w = mapper.map(mapper.to_device(ds[i]), res.c2w) if mapper.mapping_due else res.c2w
        mapper.record(ds[i], c2w, res.iter_ms)
    np.testing.assert_array_equal(np.stack(mapper.traj.c2w), np.stack(whole.traj.c2w))
    assert len(mapper.tracking_ms) == len(whole.tracking_ms) == 9


@pytest.mark.parametrize("activation", ["pre", "none"])
def test_the_other_sdf_activations_track_and_map(tmp_path, cache, activation):
    """The activation ablation's other two settings run the whole per-frame algorithm (pre once
    failed at the first tracked frame: its corner weights were built in place, which autograd
    cannot follow to the pose)."""
    from neuv_slam.datasets import make_dataset
    from neuv_slam.runs.runner import run_slam

    extra = (f"field.sdf_activation={activation}", "data.max_frames=8", "mapping.final_iters=0")
    cfg = sf.slam_config(cache, *extra)
    (tmp_path / "run").mkdir()
    metrics = run_slam(cfg, make_dataset(cfg.data), tmp_path / "run")
    assert metrics["complete"] is True and metrics["tracking"]["lost_frames"] == 0
    assert metrics["ate"]["rmse_cm"] < 2.0
