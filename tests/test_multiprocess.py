"""The two-process mode (issue 4): accuracy against sequential, failures, Ctrl-C, sync policy, growth.

Failures are injected through environment variables (neuv_slam/runs/multiprocess.py, FAIL_ENV):
the failing child prints the unix time of its failure, so "exits within seconds" is measured from
the failure itself rather than from process start-up.
"""

from __future__ import annotations

import json
import os
import re
import signal
import time

import pytest
import slam_fixtures as sf
import torch

from neuv_slam.datasets import make_dataset
from neuv_slam.runs.folder import is_complete
from neuv_slam.runs.multiprocess import FAIL_ENV, FAIL_KIND_ENV, ProcessFailed, split_threads
from neuv_slam.runs.runner import run_slam

FAILURE_TO_EXIT_S = 5.0
pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return sf.scene_cache(tmp_path_factory)


def _failure_time(stderr: str) -> float:
    match = re.search(r"injected \w+ failure at frame \d+, unix time ([\d.]+)", stderr)
    assert match, stderr
    return float(match.group(1))


def test_split_threads():
    assert split_threads(1) == (1, 1)
    assert split_threads(2) == (1, 1)
    assert split_threads(7) == (3, 4)
    assert split_threads(16) == (8, 8)


def test_finishes_with_ate_within_2x_of_sequential(tmp_path_factory, tmp_path, cache):
    _, sequential = sf.sequential_run(tmp_path_factory, cache)
    out = tmp_path / "run"
    cfg = sf.slam_config(cache, "slam.mode=multiprocess", f"output.dir={out}")
    metrics = run_slam(cfg, make_dataset(cfg.data), out)
    assert metrics["complete"] is True and metrics["frames"] == sf.N_FRAMES
    for name in ("traj_est.tum", "traj_est.txt", "mesh.ply", "checkpoint.pt", "metrics.json"):
        assert (out / name).is_file(), name
    assert len(sf.poses(out)) == sf.N_FRAMES
    mp_ate, seq_ate = metrics["ate"]["rmse_cm"], sequential["ate"]["rmse_cm"]
    print(f"ATE RMSE multiprocess {mp_ate:.2f} cm, sequential {seq_ate:.2f} cm")
    assert mp_ate <= 2 * seq_ate
    lags = metrics["sync"]["lags"]
    assert len(lags) == sf.N_FRAMES - 1 and 1 <= min(lags) and max(lags) <= cfg.slam.max_lag


@pytest.mark.parametrize("role", ["mapper", "tracker"])
def test_child_exception_exits_nonzero_with_its_error(tmp_path, cache, role):
    out = tmp_path / "run"
    args = sf.cli_args(cache, out, "slam.mode=multiprocess")
    env = sf.cli_env(**{FAIL_ENV[role]: "3"})
    code, err = sf.run_cli(args, env, tmp_path, timeout=120)
    exited = time.time()
    assert code == 1, err
    assert f"the {role} process failed" in err
    assert f"RuntimeError: {role} failure injected at frame 3" in err  # the child's traceback
    assert exited - _failure_time(err) < FAILURE_TO_EXIT_S
    assert (out / "config.yaml").is_file() and not is_complete(out)
    sf.assert_gone(sf.child_pids(out / "log.txt"))


@pytest.mark.parametrize("role", ["mapper"])
def test_child_crash_without_traceback(tmp_path, cache, monkeypatch, capfd, role):
    """A child killed outright (no traceback) is seen through its exit code. The mapper is the
    harder case: the state never arrives, and the tracker's next transfer from it breaks too."""
    monkeypatch.setenv(FAIL_ENV[role], "2")
    monkeypatch.setenv(FAIL_KIND_ENV, "kill")
    out = tmp_path / "run"
    out.mkdir()
    cfg = sf.slam_config(cache, "slam.mode=multiprocess", "data.max_frames=8")
    with pytest.raises(
        ProcessFailed, match=f"the {role} process failed:\ndied \\(killed by SIGKILL"
    ):
        run_slam(cfg, make_dataset(cfg.data), out)
    assert time.time() - _failure_time(capfd.readouterr().err) < FAILURE_TO_EXIT_S
    assert not is_complete(out)


def test_a_child_killed_halfway_through_an_event_fails_the_run(tmp_path, cache):
    """The mapper dies (SIGKILL) after writing part of an event (NEUV_SLAM_FAIL_KIND=half): the
    parent's read of it would wait for the rest for ever, yet the run must fail with the cause."""
    out = tmp_path / "run"
    args = sf.cli_args(cache, out, "slam.mode=multiprocess")
    env = sf.cli_env(**{FAIL_ENV["mapper"]: "2", FAIL_KIND_ENV: "half"})
    code, err = sf.run_cli(args, env, tmp_path, timeout=120)
    exited = time.time()
    assert code == 1, err
    assert "the mapper process failed (died (killed by SIGKILL)" in err
    assert exited - _failure_time(err) < FAILURE_TO_EXIT_S
    assert not is_complete(out)
    sf.assert_gone(sf.child_pids(out / "log.txt"))


def test_ctrl_c_to_the_process_group_then_resume(tmp_path, cache):
    """A terminal's Ctrl-C reaches the parent and both children while the children are still
    starting up: they must ignore it from their first instruction, the parent must stop them
    cleanly and write a checkpoint. `--resume` (still two processes) then completes the run.

    The resumed part also checks the sync policy (a fast tracker is held max_lag frames ahead of a
    slow mapper) and map growth across processes (a 64-row initial capacity grows many times, and
    the tracker's copy follows each published version).
    """
    out = tmp_path / "run"
    max_lag, n = 3, 10
    extra = [
        "slam.mode=multiprocess",
        f"slam.max_lag={max_lag}",
        f"data.max_frames={n}",
        "tracking.iters=4",
        "mapping.iters=10",
        "mapping.first_iters=20",
        "map.initial_capacity=64",
        "output.render_frames=0",
    ]
    env = sf.cli_env()
    proc = sf.start_cli(
        sf.cli_args(cache, out, *extra), env, tmp_path / "first", start_new_session=True
    )
    sf.wait_for_log(out / "log.txt", r"started the tracker \(pid \d+\), the mapper", proc, 60)
    # The children are now importing torch (seconds): a Ctrl-C that killed them would show.
    os.killpg(proc.pid, signal.SIGINT)
    code, err = sf.finish(proc, tmp_path / "first", timeout=90)
    assert code == 130, err
    assert "KeyboardInterrupt" not in err and "process failed" not in err, err
    sf.assert_gone(sf.child_pids(out / "log.txt"))
    done = sf.final_state(out)["frames_done"]
    assert 1 <= done < n
    assert not is_complete(out)

    code, err = sf.run_cli(["--resume", str(out)], env, tmp_path / "resume", timeout=180)
    assert code == 0, err
    assert is_complete(out) and len(sf.poses(out)) == n
    sync = json.loads((out / "metrics.json").read_text())["sync"]
    assert sync["frames"] == list(range(done, n))
    lags, versions, vertices = sync["lags"], sync["map_versions"], sync["map_vertices"]
    print(f"resumed at frame {done}; lags {lags}; map versions {versions}")
    assert all(1 <= lag <= max_lag for lag in lags)
    assert max_lag in lags  # the tracker is faster, so it does run ahead, up to the bound
    assert versions == sorted(versions) and versions[-1] > versions[0]
    assert vertices == sorted(vertices) and vertices[-1] > vertices[0] > 64


def test_children_leave_when_the_parent_dies(tmp_path, cache):
    """SIGKILL gives the parent no chance to stop its children: they must notice and leave."""
    out = tmp_path / "run"
    args = sf.cli_args(cache, out, "slam.mode=multiprocess")
    proc = sf.start_cli(args, sf.cli_env(), tmp_path)
    sf.wait_for_log(out / "log.txt", r" frame 2: \d+ sparse", proc, timeout=90)
    proc.kill()
    proc.wait(timeout=10)
    sf.assert_gone(sf.child_pids(out / "log.txt"), timeout=10)


def test_a_child_blocked_in_a_read_leaves_when_the_parent_dies(tmp_path, cache):
    """A mapper stuck for good in a read (as on a queue message whose writer was killed halfway,
    NEUV_SLAM_FAIL_KIND=block) cannot reach its loop's checks: its watch on the parent ends it."""
    out = tmp_path / "run"
    args = sf.cli_args(cache, out, "slam.mode=multiprocess")
    env = sf.cli_env(**{FAIL_ENV["mapper"]: "2", FAIL_KIND_ENV: "block"})
    proc = sf.start_cli(args, env, tmp_path)
    sf.wait_for_log(out / "log.txt", r" frame 1: \d+ sparse", proc, timeout=90)
    time.sleep(1.0)  # the mapper reaches frame 2 and blocks
    proc.kill()
    proc.wait(timeout=10)
    sf.assert_gone(sf.child_pids(out / "log.txt"), timeout=10)


@pytest.mark.parametrize("optimizer", ["sparse_adam", "adam"])
def test_map_deltas_keep_a_copy_equal_to_the_map(tmp_path_factory, optimizer):
    """The two-process mode's map sharing, in one process: a copy loaded once (version 0), then
    given NeuralMap.delta after every mapping step, equals the mapper's map every time (arrays,
    every used field row, decoder), and a delta holds only what changed (sparse gradients)."""
    from neuv_slam.slam.system import SlamSystem

    cache = sf.scene_cache(tmp_path_factory)
    cfg = sf.slam_config(cache, "mapping.iters=3", f"mapping.vertex_optimizer={optimizer}")
    ds = make_dataset(cfg.data)
    mapper, copy = SlamSystem(cfg, "cpu"), SlamSystem(cfg, "cpu")
    mapper.process(ds[0])
    copy.nmap.load_state_dict(mapper.nmap.state_dict())
    since = mapper.nmap.hmv.counts()
    mapper.mapper.record_changes()
    for i in range(1, 6):
        mapper.process(ds[i])
        delta = mapper.nmap.delta(since, mapper.mapper.changed_rows())
        since = mapper.nmap.hmv.counts()
        copy.nmap.apply_delta(delta)
        a, b = mapper.nmap, copy.nmap
        for name in ("sparse_keys", "dense_keys", "sparse_vertices", "dense_vertices"):
            assert torch.equal(getattr(a.hmv, name), getattr(b.hmv, name)), name
        assert torch.equal(a.hmv.vertex_coords, b.hmv.vertex_coords)
        n = a.hmv.num_vertices
        assert torch.equal(a.field.sdf_raw[:n], b.field.sdf_raw[:n])
        assert torch.equal(a.field.feat[:n], b.field.feat[:n])
        for (k, p), q in zip(
            a.field.decoder.state_dict().items(), b.field.decoder.state_dict().values(), strict=True
        ):
            assert torch.equal(p, q), k
        probe = a.hmv.vertex_positions(torch.arange(n))[:50] + 0.01
        assert torch.equal(a.hmv.locate(probe)[1], b.hmv.locate(probe)[1])  # the index too
        if optimizer == "sparse_adam":
            assert delta["ids"].numel() < n  # only what changed
        else:
            assert delta["ids"].numel() == n


def test_sigterm_stops_the_two_process_run_as_ctrl_c_does():
    """The parent's handler takes SIGTERM as it takes SIGINT: the stop event is set (then the run
    writes its outputs and a checkpoint, test_sigint_*), and a second signal aborts."""
    import threading

    from neuv_slam.runs.multiprocess import _sigint_sets

    event = threading.Event()
    with _sigint_sets(event):
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(0.05)
        assert event.is_set()
        with pytest.raises(KeyboardInterrupt):
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(0.05)
    assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL


def test_the_tracker_applies_no_map_version_of_a_frame_too_recent():
    """The tracker's map copy (workers._MapView): versions that arrive early wait until the frame
    being tracked may see them, so the map each frame is tracked against, and the trajectory, do
    not depend on the processes' timing; a lost version is an error."""
    import queue
    from types import SimpleNamespace

    from neuv_slam.runs.workers import _MapView

    applied = []
    nmap = SimpleNamespace(
        load_state_dict=lambda state: applied.append(("whole", state)),
        apply_delta=lambda delta: applied.append(("delta", delta)),
    )
    maps = queue.Queue()
    link = SimpleNamespace(
        maps=maps, leaving=lambda: False, stop=SimpleNamespace(is_set=lambda: False)
    )
    view = _MapView(SimpleNamespace(nmap=nmap), link)
    view.receive(block=False)  # nothing yet
    assert view.received == -1
    maps.put({"version": 0, "upto": 4, "nmap": "map", "start": 5, "motion": None})
    for version, upto in ((1, 5), (2, 6), (3, 8)):  # frame 7 was not mapped
        maps.put({"version": version, "upto": upto, "delta": f"d{version}"})
    view.wait_for(3)  # all four have arrived, early
    view.apply_upto(3)  # frame 5 with max_lag 2: the whole map only, though it holds frame 4
    assert applied == [("whole", "map")] and (view.version, view.upto) == (0, 4)
    view.apply_upto(5)
    assert applied[1:] == [("delta", "d1")] and view.upto == 5
    view.apply_upto(7)  # the map as the mapper left it after frame 7: that of frame 6
    assert applied[2:] == [("delta", "d2")] and (view.version, view.upto) == (2, 6)
    view.apply_upto(8)
    assert applied[3:] == [("delta", "d3")] and view.version == 3
    maps.put({"version": 5, "upto": 10, "delta": "d5"})
    with pytest.raises(RuntimeError, match="map version 5 after 3: one lost"):
        view.receive(block=False)
