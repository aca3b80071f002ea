"""Shared pieces of the SLAM tests: the small synthetic sequence, its settings, CLI runs, shared runs.

The scene (80x60, 30 frames) is generated once per session into a temporary cache. Results that
several test modules judge (the sequential run, the CLI run) are memoised in this module, which
Python imports once, so each is computed once per session whichever module asks first.

Every run uses one torch thread (in-process: torch.set_num_threads(1); subprocesses:
OMP_NUM_THREADS=1). Bitwise comparisons need a fixed thread count, and on this shared 2-core
machine OpenMP's spinning threads make a 2-thread process several times slower than a 1-thread one.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from neuv_slam.config import Config, load_config
from neuv_slam.datasets import make_dataset
from neuv_slam.runs.runner import run_slam
from neuv_slam.slam.trajectory import on_keyframes

REPO = Path(__file__).resolve().parent.parent
DEMO = REPO / "configs" / "demo.yaml"
N_FRAMES = 30
SCENE = [
    "data.synthetic.width=80",
    "data.synthetic.height=60",
    f"data.synthetic.n_frames={N_FRAMES}",
]
# The paper's algorithm at a size the CPU tests afford: fewer rays and iterations, the border
# scaled with the image (20 px at 320 wide).
SMALL = [
    "tracking.border=4",
    "tracking.rays=128",
    "tracking.iters=20",
    "mapping.rays=512",
    "mapping.iters=8",
    "mapping.first_iters=60",
    "mapping.final_iters=20",
    "output.render_frames=2",
]
FAIL_VARS = ("NEUV_SLAM_FAIL_MAPPER_AT", "NEUV_SLAM_FAIL_TRACKER_AT", "NEUV_SLAM_FAIL_KIND")

_memo: dict[str, Any] = {}


def memo(key: str, make: Callable[[], Any]) -> Any:
    """`make()` once per session under `key`."""
    if key not in _memo:
        _memo[key] = make()
    return _memo[key]


def overrides(cache: Path, *extra: str) -> list[str]:
    return [f"data.synthetic.cache_dir={cache}", *SCENE, *SMALL, *extra]


def slam_config(cache: Path, *extra: str) -> Config:
    return load_config(DEMO, overrides(cache, *extra))


def scene_cache(tmp_path_factory) -> Path:
    """The cache folder holding the generated scene."""

    def make() -> Path:
        cache = tmp_path_factory.mktemp("synthetic_cache")
        make_dataset(slam_config(cache).data)[0]
        return cache

    torch.set_num_threads(1)
    return memo("scene", make)


def cli_args(cache: Path, out: Path, *extra: str) -> list[str]:
    sets = [a for o in overrides(cache, *extra) for a in ("--set", o)]
    return [str(DEMO), "--output", str(out), *sets]


def cli_env(**extra: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k not in FAIL_VARS}
    env.update(OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", PYTHONUNBUFFERED="1", **extra)
    return env


def start_cli(args: list[str], env: dict[str, str], logs: Path, **popen) -> subprocess.Popen:
    """`python -m neuv_slam.run ARGS` in the background; stdout/stderr go to files under `logs`."""
    logs.mkdir(parents=True, exist_ok=True)
    return subprocess.Popen(
        [sys.executable, "-m", "neuv_slam.run", *args],
        cwd=REPO,
        env=env,
        stdout=open(logs / "stdout.txt", "w"),
        stderr=open(logs / "stderr.txt", "w"),
        **popen,
    )


def finish(proc: subprocess.Popen, logs: Path, timeout: float) -> tuple[int, str]:
    """Wait for the CLI (killing it after `timeout` s, which fails the test); (exit code, stderr)."""
    try:
        code = proc.wait(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
        raise AssertionError(f"the CLI did not finish within {timeout} s") from None
    return code, (logs / "stderr.txt").read_text()


def run_cli(args: list[str], env: dict[str, str], logs: Path, timeout: float) -> tuple[int, str]:
    return finish(start_cli(args, env, logs), logs, timeout)


def wait_for_log(log: Path, pattern: str, proc: subprocess.Popen, timeout: float) -> re.Match:
    """Poll log.txt until a line matches `pattern` (fails if the process ends first)."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if log.is_file():
            match = re.search(pattern, log.read_text(), re.MULTILINE)
            if match:
                return match
        if proc.poll() is not None:
            raise AssertionError(
                f"the CLI exited ({proc.returncode}) before {pattern!r} was logged"
            )
        time.sleep(0.05)
    raise AssertionError(f"{pattern!r} not in {log} within {timeout} s")


def child_pids(log: Path) -> list[int]:
    """The tracker's and mapper's pids, from a multiprocess run's log.txt."""
    match = re.search(
        r"started the tracker \(pid (\d+)\), the mapper \(pid (\d+)\)", log.read_text()
    )
    assert match, f"{log}: no 'started the tracker' line"
    return [int(match.group(1)), int(match.group(2))]


def assert_gone(pids: list[int], timeout: float = 5.0) -> None:
    """The processes have ended (not even left as zombies) within `timeout` s."""
    end = time.monotonic() + timeout
    while any(Path(f"/proc/{pid}").exists() for pid in pids) and time.monotonic() < end:
        time.sleep(0.05)
    left = [pid for pid in pids if Path(f"/proc/{pid}").exists()]
    assert not left, f"processes {left} outlived the run"


def final_state(run_dir: Path) -> dict:
    return torch.load(run_dir / "checkpoint.pt", weights_only=True, map_location="cpu")


def estimate(run_dir: Path) -> np.ndarray:
    """(N, 4, 4) what traj_est.* must hold: the checkpoint's poses on its refined keyframes."""
    state = final_state(run_dir)
    keyframes = {k["index"]: k["c2w"].double().numpy() for k in state["mapper"]["keyframes"]}
    return on_keyframes(poses(run_dir), state["traj"]["indices"], keyframes)


def poses(run_dir: Path) -> np.ndarray:
    """(N, 4, 4) float64 estimated c2w from the checkpoint (exact, unlike the text files)."""
    return np.stack(final_state(run_dir)["traj"]["c2w"])


def sequential_run(tmp_path_factory, cache: Path) -> tuple[Path, dict]:
    """The reference run: sequential, in-process, default seed. (run folder, metrics)."""

    def make() -> tuple[Path, dict]:
        out = tmp_path_factory.mktemp("sequential_run")
        cfg = slam_config(cache, f"output.dir={out}")
        metrics = run_slam(cfg, make_dataset(cfg.data), out)
        return out, metrics

    return memo("sequential", make)


def cli_run(tmp_path_factory, cache: Path) -> Path:
    """The same run through the command line (in-process `main`): a complete run folder."""
    from neuv_slam.run import main

    def make() -> Path:
        out = tmp_path_factory.mktemp("cli") / "run"
        assert main(cli_args(cache, out)) == 0
        return out

    return memo("cli", make)
