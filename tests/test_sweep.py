"""Sweeps: grid expansion, resumption (finished runs skipped, half-finished re-run), pool, Ray.

No real SLAM runs here: the runner is either an in-process fake or the real subprocess runner with
a fake SLAM command (a tiny script that writes the completion marker).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

from neuv_slam.config import ConfigError
from neuv_slam.experiments.sweep import (
    GridError,
    execute_job,
    expand_grid,
    grid_from_dict,
    load_grid,
    run_jobs,
    run_state,
    validate_grid,
)

REPO = Path(__file__).resolve().parents[1]

FAKE_SLAM = """\
import json, sys
from pathlib import Path
calls, config, argv = sys.argv[1], sys.argv[2], sys.argv[3:]
out = Path(argv[argv.index("--output") + 1])
sets = [argv[i + 1] for i, a in enumerate(argv) if a == "--set"]
with open(calls, "a") as f:
    f.write(f"run {out.name}\\n")
out.mkdir(parents=True)
(out / "config.yaml").write_text(json.dumps({"config": config, "sets": sets}))
print("fake slam", out, flush=True)
if "fail=1" in sets:
    sys.exit(3)
(out / "metrics.json").write_text(json.dumps({"complete": True, "sets": sets}))
"""

FAKE_EVAL = """\
import json, sys
from pathlib import Path
calls, out = sys.argv[1], Path(sys.argv[2])
with open(calls, "a") as f:
    f.write(f"eval {out.name}\\n")
m = json.loads((out / "metrics.json").read_text())
m["eval"] = {"complete": True}
(out / "metrics.json").write_text(json.dumps(m))
"""


def _grid(**extra) -> dict:
    return {"configs": ["configs/replica/room0.yaml", "configs/tum/fr1_xyz.yaml"], **extra}


# ---------------------------------------------------------------------------------------------------
# Grid expansion.


def test_builtin_grids_expand_to_the_papers_ablations(tmp_path):
    canny = expand_grid(load_grid("canny"), tmp_path, eval_command=None)
    assert [j.job_id for j in canny][:2] == [
        "replica/room0/30_60/seed0",
        "replica/room0/30_90/seed0",
    ]
    pairs = [tuple(a for a in j.run_argv if a.startswith("map.canny")) for j in canny]
    expected = "30:60 30:90 50:100 50:150 70:140 70:210 90:180 90:270".split()
    assert pairs == [
        (f"map.canny_low={p.split(':')[0]}", f"map.canny_high={p.split(':')[1]}") for p in expected
    ]
    activation = expand_grid(load_grid("activation"), tmp_path, eval_command=None)
    assert len(activation) == 8 * 3
    assert {a for j in activation for a in j.run_argv if a.startswith("field.")} == {
        "field.sdf_activation=post",
        "field.sdf_activation=pre",
        "field.sdf_activation=none",
    }
    resolution = load_grid("resolution")
    assert [(v.name, dict(v.overrides)) for v in resolution.variants] == [
        ("multires", {"map.voxel_size": 0.2, "map.multires": True}),
        (
            "single0.1",
            {"map.voxel_size": 0.1, "map.multires": False, "output.mesh_spacing": 0.025},
        ),
        ("single0.2", {"map.voxel_size": 0.2, "map.multires": False}),
    ]
    job = expand_grid(resolution, tmp_path, eval_command=None)[1]
    assert job.out_dir == tmp_path / "replica/room0/single0.1/seed0"
    assert job.run_argv[-6:] == (
        "--set",
        "map.voxel_size=0.1",
        "--set",
        "map.multires=false",
        "--set",
        "output.mesh_spacing=0.025",
    )
    assert Path(job.run_argv[3]).is_file()  # built-in configs resolve against the repository


def test_yaml_grid_axes_variants_seeds_and_overrides_in_order(tmp_path):
    path = tmp_path / "g.yaml"
    path.write_text(
        """
configs:
  - configs/replica/room0.yaml
  - {config: configs/tum/fr1_xyz.yaml, set: {data.root: /data/tum/fr1}}
seeds: [3, 4]
set: {data.downscale: 2}
variants:
  - {name: fast, set: {tracking.iters: 5}}
  - {name: slow, set: {tracking.iters: 50}}
axes:
  field.sdf_activation: [post, none]
"""
    )
    grid = load_grid(str(path))
    assert grid.name == "g"
    jobs = expand_grid(grid, tmp_path / "out", extra_set=["device=cuda"], preset="fast")
    assert len(jobs) == 2 * 2 * 2 * 2
    ids = [j.job_id for j in jobs]
    assert ids[:3] == [
        "replica/room0/fast_sdf_activation=post/seed3",
        "replica/room0/fast_sdf_activation=post/seed4",
        "replica/room0/fast_sdf_activation=none/seed3",
    ]
    tum = jobs[-1]
    assert tum.job_id == "tum/fr1_xyz/slow_sdf_activation=none/seed4"
    sets = [tum.run_argv[i + 1] for i, a in enumerate(tum.run_argv) if a == "--set"]
    # seed first, then grid-wide, per-config, variant overrides, and the command line last.
    assert sets == [
        "seed=4",
        "data.downscale=2",
        "data.root=/data/tum/fr1",
        "tracking.iters=50",
        "field.sdf_activation=none",
        "device=cuda",
    ]
    assert tum.run_argv[1:5] == ("-m", "neuv_slam.run", "configs/tum/fr1_xyz.yaml", "--output")
    assert "--preset" in tum.run_argv and tum.eval_argv[-1] == str(tum.out_dir)
    plain = expand_grid(grid_from_dict(_grid(), "test", "plain"), tmp_path, eval_command=None)
    assert [j.job_id for j in plain] == ["replica/room0/seed0", "tum/fr1_xyz/seed0"]


@pytest.mark.parametrize(
    ("grid", "match"),
    [
        (_grid(sets={"a": 1}), "unknown key 'sets'"),
        (_grid(set={"seed": 1}), "'seed' is the sweep's own axis"),
        (_grid(seeds=[]), "seeds must be a non-empty list"),
        (_grid(variants=[{"name": "a b"}, {"name": "a_b"}]), "collide as folder names: a_b"),
        (_grid(axes={"map.multires": []}), "non-empty list"),
        (_grid(variants=[{"set": {"x": 1}}]), r"variants\[0\]: expected \{name"),
    ],
)
def test_malformed_grids_are_errors_naming_the_key(grid, match):
    with pytest.raises(GridError, match=match):
        grid_from_dict(grid, "test.yaml", "t")


def test_validate_grid_catches_a_typo_before_any_job_starts():
    grid = grid_from_dict(
        {
            "configs": [str(REPO / "configs/demo.yaml")],
            "variants": [{"name": "v", "set": {"map.canny_lo": 3}}],
        },
        "test",
        "t",
    )
    with pytest.raises(ConfigError, match=r"variant 'v'.*unknown config key 'map.canny_lo'"):
        validate_grid(grid)
    validate_grid(load_grid("canny"))  # the built-in grids are valid against the schema


# ---------------------------------------------------------------------------------------------------
# Resumption, with an in-process fake runner.


class FakeRunner:
    """Records calls; a run writes the completion marker unless told to fail or to forget it."""

    def __init__(self, fail: set[str] = frozenset(), no_marker: set[str] = frozenset()):
        self.calls: list[tuple[str, str]] = []
        self.fail, self.no_marker = fail, no_marker

    def __call__(self, argv, log_path, env) -> int:
        if "--output" in argv:
            out = Path(argv[argv.index("--output") + 1])
            self.calls.append(("run", out.name))
            out.mkdir(parents=True)
            (out / "config.yaml").write_text("fake")
            if out.name in self.fail:
                log_path.parent.mkdir(parents=True, exist_ok=True)
                log_path.write_text("Traceback ...\nRuntimeError: mapper died\n")
                return 1
            if out.name not in self.no_marker:
                (out / "metrics.json").write_text(json.dumps({"complete": True, "ate": {}}))
            return 0
        out = Path(argv[-1])
        self.calls.append(("eval", out.name))
        m = json.loads((out / "metrics.json").read_text())
        (out / "metrics.json").write_text(json.dumps({**m, "eval": {"complete": True}}))
        return 0


def _jobs(tmp_path: Path, seeds=(0, 1, 2, 3)):
    grid = grid_from_dict({"configs": ["configs/demo.yaml"], "seeds": list(seeds)}, "t", "t")
    return expand_grid(grid, tmp_path / "out", eval_command=("eval",))


def test_resumption_skips_finished_runs_and_reruns_half_finished_ones(tmp_path):
    jobs = _jobs(tmp_path)
    done, half, unevaluated, _new = (j.out_dir for j in jobs)
    for d in (done, half, unevaluated):
        d.mkdir(parents=True)
    (done / "metrics.json").write_text(json.dumps({"complete": True, "eval": {"complete": True}}))
    (half / "config.yaml").write_text("crashed mid-run")
    (half / "metrics.json").write_text('{"frames": 10')  # cut short while writing
    (unevaluated / "metrics.json").write_text(json.dumps({"complete": True, "x": 1}))
    assert [run_state(j.out_dir) for j in jobs] == ["done", "partial", "needs_eval", "new"]

    runner = FakeRunner()
    results = run_jobs(jobs, runner=runner)
    assert [r.status for r in results] == ["skipped", "ran", "evaluated", "ran"]
    assert runner.calls == [
        ("run", "seed1"),
        ("eval", "seed1"),
        ("eval", "seed2"),
        ("run", "seed3"),
        ("eval", "seed3"),
    ]
    # The half-finished folder was moved aside whole, not deleted, and re-run from scratch.
    stale = Path(results[1].moved_to)
    assert stale == tmp_path / "out/_stale/demo/seed1.0"
    assert (stale / "config.yaml").read_text() == "crashed mid-run"
    assert json.loads((half / "metrics.json").read_text())["complete"] is True
    assert json.loads((unevaluated / "metrics.json").read_text())["x"] == 1  # not re-run

    again = FakeRunner()
    assert [r.status for r in run_jobs(jobs, runner=again)] == ["skipped"] * 4
    assert again.calls == []


def test_failed_runs_are_reported_and_retried_next_time(tmp_path):
    jobs = _jobs(tmp_path, seeds=(0, 1))
    results = run_jobs(jobs, runner=FakeRunner(fail={"seed0"}, no_marker={"seed1"}))
    assert [r.status for r in results] == ["failed", "failed"]
    assert "exited with code 1" in results[0].message and "mapper died" in results[0].message
    assert 'lacks "complete": true' in results[1].message
    assert [run_state(j.out_dir) for j in jobs] == ["partial", "partial"]
    runner = FakeRunner()
    assert [r.status for r in run_jobs(jobs, runner=runner)] == ["ran", "ran"]
    assert sorted(p.name for p in (tmp_path / "out/_stale/demo").iterdir()) == [
        "seed0.0",
        "seed1.0",
    ]


# ---------------------------------------------------------------------------------------------------
# Real subprocesses with a fake SLAM command: local pool and Ray run the same jobs.


def _subprocess_jobs(tmp_path: Path, seeds=(0, 1, 2)):
    (tmp_path / "fake_slam.py").write_text(FAKE_SLAM)
    (tmp_path / "fake_eval.py").write_text(FAKE_EVAL)
    calls = tmp_path / "calls.txt"
    grid = grid_from_dict(
        {
            "configs": ["configs/replica/room0.yaml"],
            "seeds": list(seeds),
            "variants": [{"name": "a", "set": {"x": 1}}, {"name": "b", "set": {"fail": 1}}],
        },
        "t",
        "t",
    )
    jobs = expand_grid(
        grid,
        tmp_path / "out",
        slam_command=(sys.executable, str(tmp_path / "fake_slam.py"), str(calls)),
        eval_command=(sys.executable, str(tmp_path / "fake_eval.py"), str(calls)),
        threads_per_job=1,
    )
    return jobs, calls


def _check_first_and_second_pass(jobs, calls, run):
    first = run(jobs)
    n = len(jobs) // 2
    assert [r.status for r in first] == ["ran"] * n + ["failed"] * n
    lines = calls.read_text().splitlines()
    assert sorted(lines) == sorted(
        [f"run seed{s}" for s in range(n)] * 2 + [f"eval seed{s}" for s in range(n)]
    )
    log = jobs[0].log_dir / "replica__room0__a__seed0.run.log"
    assert "fake slam" in log.read_text() and "--set seed=0 --set x=1" in log.read_text()
    assert "exited with code 3" in first[-1].message
    m = json.loads((jobs[1].out_dir / "metrics.json").read_text())
    assert m["sets"] == ["seed=1", "x=1"] and m["eval"]["complete"] is True
    calls.write_text("")
    second = run(jobs)
    assert [r.status for r in second] == ["skipped"] * n + ["failed"] * n
    assert sorted(calls.read_text().splitlines()) == sorted(f"run seed{s}" for s in range(n))


def test_local_pool_runs_subprocess_jobs_resumably(tmp_path):
    jobs, calls = _subprocess_jobs(tmp_path)
    _check_first_and_second_pass(jobs, calls, lambda js: run_jobs(js, max_workers=2))


def test_ray_backend_runs_the_same_jobs_on_a_local_instance(tmp_path):
    ray = pytest.importorskip("ray", reason="ray not installed (optional extra: pip install ray)")
    jobs, calls = _subprocess_jobs(tmp_path, seeds=(0, 1))
    ray.init(num_cpus=1, include_dashboard=False, log_to_driver=False)
    try:
        _check_first_and_second_pass(jobs, calls, lambda js: run_jobs(js, ray_address="local"))
    finally:
        ray.shutdown()


def test_execute_job_never_raises(tmp_path):
    job = _jobs(tmp_path, seeds=(0,))[0]

    def broken(argv, log_path, env):
        raise OSError("no such executable")

    result = execute_job(job, broken)
    assert result.status == "failed" and "OSError: no such executable" in result.message


def test_every_public_name_imports():
    import neuv_slam.experiments.sweep as sweep
    import neuv_slam.experiments.sweep_grid as sweep_grid

    for module in (sweep, sweep_grid):
        assert all(hasattr(module, name) for name in module.__all__), module.__name__
