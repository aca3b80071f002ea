"""Running sweep jobs resumably: serially, on a local pool, or as Ray tasks.

Jobs come from neuv_slam/experiments/sweep_grid.py (re-exported here). Each job runs its SLAM command and
then its evaluation as subprocesses, logs in `<output>/_logs/`.

Resumption (see `run_state`): a folder whose `metrics.json` has `"complete": true` (written last
by the pipeline) and an `eval.complete` entry (written last by eval_run) is skipped; a complete run
that was never evaluated is only evaluated; any other existing folder is half-finished and is moved
to `<output>/_stale/` before the job re-runs from scratch (folders starting with `_` are never run
folders).

Backends: serial, a local pool (`max_workers` threads, each waiting on its job's subprocesses, so
the jobs run in parallel processes), or Ray (one task per job; Ray is an optional extra). With Ray
the output folder must be on a file system every node sees at the same path (the run folders are
the results), and the repository must be installed on every node.
"""

from __future__ import annotations

import dataclasses
import os
import shutil
import subprocess
import time
import traceback
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from neuv_slam.experiments.sweep_grid import (
    BUILTIN_GRIDS,
    EVAL_SCRIPT,
    SLAM_COMMAND,
    Grid,
    GridError,
    Job,
    SceneSpec,
    Variant,
    expand_grid,
    format_value,
    grid_from_dict,
    load_grid,
    scene_label,
    slug,
    validate_grid,
)
from neuv_slam.runs.folder import METRICS, read_metrics

__all__ = [
    "BUILTIN_GRIDS",
    "EVAL_SCRIPT",
    "SLAM_COMMAND",
    "Grid",
    "GridError",
    "Job",
    "JobResult",
    "RunState",
    "SceneSpec",
    "Variant",
    "execute_job",
    "expand_grid",
    "format_value",
    "grid_from_dict",
    "load_grid",
    "results_to_json",
    "run_jobs",
    "run_state",
    "scene_label",
    "subprocess_runner",
    "validate_grid",
]

RunState = Literal["done", "needs_eval", "partial", "new"]
Runner = Callable[[Sequence[str], Path, Mapping[str, str]], int]


@dataclass
class JobResult:
    job_id: str
    out_dir: str
    status: Literal["skipped", "ran", "evaluated", "failed"]
    seconds: float = 0.0
    message: str = ""
    moved_to: str | None = None  # where a half-finished folder was moved


# ---------------------------------------------------------------------------------------------------
# Resumption and execution.


def _read_metrics(out_dir: Path) -> dict | None:
    try:
        data = read_metrics(out_dir)
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) and data else None


def run_state(out_dir: str | Path, *, need_eval: bool = True) -> RunState:
    """Where a run folder stands.

    "done": metrics.json has `"complete": true` (and, if need_eval, `eval.complete` true);
    "needs_eval": complete but not evaluated; "partial": the folder exists otherwise (a run that
    crashed, was killed, or wrote an unreadable metrics.json); "new": no folder (or an empty one).
    """
    out_dir = Path(out_dir)
    if not out_dir.exists() or (out_dir.is_dir() and not any(out_dir.iterdir())):
        return "new"
    metrics = _read_metrics(out_dir)
    if metrics is None or metrics.get("complete") is not True:
        return "partial"
    evaluated = isinstance(metrics.get("eval"), dict) and metrics["eval"].get("complete") is True
    return "done" if evaluated or not need_eval else "needs_eval"


def subprocess_runner(argv: Sequence[str], log_path: Path, env: Mapping[str, str]) -> int:
    """Run argv with stdout and stderr appended to log_path; returns the exit code."""
    log_path.parent.mkdir(parents=True, exist_ok=True)
    with open(log_path, "a") as log:
        log.write(f"$ {' '.join(argv)}\n")
        log.flush()
        proc = subprocess.run(
            list(argv), stdout=log, stderr=subprocess.STDOUT, env={**os.environ, **env}
        )
    return proc.returncode


def _tail(path: Path, n: int = 5) -> str:
    try:
        lines = path.read_text(errors="replace").splitlines()
    except OSError:
        return ""
    return " | ".join(lines[-n:])


def _move_aside(job: Job) -> Path:
    base = job.stale_dir / job.job_id
    base.parent.mkdir(parents=True, exist_ok=True)
    k = 0
    while (target := base.with_name(f"{base.name}.{k}")).exists():
        k += 1
    shutil.move(str(job.out_dir), str(target))
    return target


def execute_job(job: Job, runner: Runner = subprocess_runner) -> JobResult:
    """Run one job resumably (see `run_state`); never raises, failures are returned as results."""
    start = time.perf_counter()
    result = JobResult(job.job_id, str(job.out_dir), "failed")
    log_stem = job.log_dir / slug(job.job_id.replace("/", "__"))
    env = dict(job.env)
    try:
        state = run_state(job.out_dir, need_eval=job.eval_argv is not None)
        if state == "done":
            result.status, result.message = "skipped", "already complete"
            return result
        if state == "partial":
            result.moved_to = str(_move_aside(job))
        if state in ("partial", "new"):
            job.out_dir.parent.mkdir(parents=True, exist_ok=True)
            log = log_stem.with_suffix(".run.log")
            rc = runner(job.run_argv, log, env)
            if rc != 0:
                result.message = f"run exited with code {rc} (log {log}): {_tail(log)}"
                return result
            if run_state(job.out_dir, need_eval=False) != "done":
                result.message = f'run exited 0 but {job.out_dir / METRICS} lacks "complete": true'
                return result
            result.status = "ran"
        if job.eval_argv is not None:
            log = log_stem.with_suffix(".eval.log")
            rc = runner(job.eval_argv, log, env)
            if rc != 0:
                result.status = "failed"
                result.message = f"eval exited with code {rc} (log {log}): {_tail(log)}"
                return result
            if run_state(job.out_dir) != "done":
                result.status = "failed"
                result.message = f"eval exited 0 but left no eval.complete in {job.out_dir}"
                return result
            if result.status != "ran":
                result.status = "evaluated"
        return result
    except Exception as e:
        result.status = "failed"
        result.message = f"{type(e).__name__}: {e}\n{traceback.format_exc()}"
        return result
    finally:
        result.seconds = time.perf_counter() - start


def run_jobs(
    jobs: Sequence[Job],
    *,
    max_workers: int = 1,
    ray_address: str | None = None,
    cpus_per_job: float = 1.0,
    gpus_per_job: float = 0.0,
    runner: Runner = subprocess_runner,
    on_result: Callable[[JobResult], None] | None = None,
) -> list[JobResult]:
    """Execute jobs (serially, on a local pool of max_workers, or as Ray tasks), results in order.

    ray_address: None = local execution; "local" starts a private Ray instance; anything else is
    passed to `ray.init(address=...)`. If Ray is already initialised in this process (e.g. by a
    caller who set its resources), that instance is used. The runner must be picklable for Ray.
    """
    if max_workers < 1:
        raise ValueError(f"max_workers must be >= 1, got {max_workers}")
    report = on_result or (lambda r: None)
    if ray_address is not None:
        return _run_ray(jobs, runner, ray_address, cpus_per_job, gpus_per_job, report)
    results: list[JobResult] = []
    if max_workers == 1:
        for job in jobs:
            results.append(execute_job(job, runner))
            report(results[-1])
        return results
    with ThreadPoolExecutor(max_workers=max_workers) as pool:
        futures = [pool.submit(execute_job, job, runner) for job in jobs]
        for fut in futures:
            results.append(fut.result())
            report(results[-1])
    return results


def _run_ray(
    jobs: Sequence[Job],
    runner: Runner,
    address: str,
    cpus: float,
    gpus: float,
    report: Callable[[JobResult], None],
) -> list[JobResult]:
    try:
        import ray
    except ImportError as e:
        raise RuntimeError(
            "--ray needs Ray, an optional extra: pip install 'neuv-slam[ray]' (or pip install ray)"
        ) from e
    started_here = not ray.is_initialized()
    if started_here:
        ray.init(address=None if address == "local" else address)
    try:
        task = ray.remote(num_cpus=cpus, num_gpus=gpus)(execute_job)
        refs = [task.remote(job, runner) for job in jobs]
        index = {ref: i for i, ref in enumerate(refs)}
        results: list[JobResult | None] = [None] * len(jobs)
        pending = list(refs)
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            for ref in done:
                i = index[ref]
                try:
                    results[i] = ray.get(ref)
                except Exception as e:  # the task itself died (worker lost, node down)
                    results[i] = JobResult(
                        jobs[i].job_id, str(jobs[i].out_dir), "failed", message=f"ray: {e}"
                    )
                report(results[i])
        return [r for r in results if r is not None]
    finally:
        if started_here:
            ray.shutdown()


def results_to_json(results: Sequence[JobResult]) -> list[dict]:
    return [dataclasses.asdict(r) for r in results]
