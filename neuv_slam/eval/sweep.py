"""Ablation sweeps: a grid of config overrides over scenes (configs) and seeds, run resumably.

A grid is a mapping (a YAML file or one of `BUILTIN_GRIDS`)::

    name: canny                              # label of the sweep (default: the file's stem)
    configs:                                 # scenes; an entry is a path or {config: PATH, set: {...}}
      - configs/replica/room0.yaml
    seeds: [0, 1, 2, 3, 4]                   # default [0]
    set: {data.downscale: 2}                 # overrides applied to every run
    variants:                                # explicit named override sets ...
      - {name: "30:60", set: {map.canny_low: 30, map.canny_high: 60}}
    axes:                                    # ... and/or a cartesian product of values per key
      field.sdf_activation: [post, pre, none]

Each job is one (config, variant, seed): `python -m neuv_slam.run CONFIG --output DIR --set seed=K
--set KEY=VALUE ...` then `scripts/eval_run.py DIR`, both as subprocesses (their logs go to
`<output>/_logs/`). Run folders are `<output>/<scene>/<variant>/seed<K>`, where `<scene>` is the config
path below its `configs/` folder without `.yaml` (e.g. `replica/room0`) and `<variant>` is left out for a
grid without variants.

Resumption (see `run_state`): a folder whose `metrics.json` has `"complete": true` (written last by the
pipeline) and an `eval.complete` entry (written last by eval_run) is skipped; a complete run that was
never evaluated is only evaluated; any other existing folder is half-finished and is moved to
`<output>/_stale/` before the job re-runs from scratch (folders starting with `_` are never run folders).

Backends: serial, a local pool (`max_workers` threads, each waiting on its job's subprocesses, so
the jobs run in parallel processes), or Ray (one task per job; Ray is an optional extra). With Ray the
output folder must be on a file system every node sees at the same path (the run folders are the
results), and the repository must be installed on every node.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import os
import re
import shutil
import subprocess
import sys
import time
import traceback
from collections.abc import Callable, Iterable, Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import yaml

__all__ = [
    "BUILTIN_GRIDS",
    "EVAL_SCRIPT",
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

REPO_ROOT = Path(__file__).resolve().parents[2]
EVAL_SCRIPT = REPO_ROOT / "scripts" / "eval_run.py"
SLAM_COMMAND = (sys.executable, "-m", "neuv_slam.run")
RunState = Literal["done", "needs_eval", "partial", "new"]
Runner = Callable[[Sequence[str], Path, Mapping[str, str]], int]

# The paper's ablations (Tables 8-11). Canny pairs are low:high hysteresis thresholds.
_CANNY_PAIRS = "30:60 30:90 50:100 50:150 70:140 70:210 90:180 90:270".split()
_REPLICA = [
    f"configs/replica/{s}.yaml"
    for s in ("room0", "room1", "room2", "office0", "office1", "office2", "office3", "office4")
]
BUILTIN_GRIDS: dict[str, dict] = {
    "canny": {
        "configs": ["configs/replica/room0.yaml"],
        "variants": [
            {
                "name": pair,
                "set": dict(
                    zip(("map.canny_low", "map.canny_high"), map(int, pair.split(":")), strict=True)
                ),
            }
            for pair in _CANNY_PAIRS
        ],
    },
    "activation": {
        "configs": _REPLICA,
        "axes": {"field.sdf_activation": ["post", "pre", "none"]},
    },
    "resolution": {
        "configs": _REPLICA,
        "variants": [
            {"name": "multires", "set": {"map.voxel_size": 0.2, "map.multires": True}},
            {"name": "single0.1", "set": {"map.voxel_size": 0.1, "map.multires": False}},
            {"name": "single0.2", "set": {"map.voxel_size": 0.2, "map.multires": False}},
        ],
    },
}


class GridError(ValueError):
    """A grid file or built-in grid is malformed (names the source and the offending key)."""


@dataclass(frozen=True)
class Variant:
    """One named set of overrides (dotted config key -> value)."""

    name: str
    overrides: tuple[tuple[str, Any], ...] = ()


@dataclass(frozen=True)
class SceneSpec:
    """One config file with overrides that apply to its runs only (e.g. its data.root)."""

    config: str
    overrides: tuple[tuple[str, Any], ...] = ()


@dataclass(frozen=True)
class Grid:
    name: str
    scenes: tuple[SceneSpec, ...]
    seeds: tuple[int, ...]
    common: tuple[tuple[str, Any], ...]
    variants: tuple[Variant, ...]  # () = one unnamed variant without overrides


@dataclass(frozen=True)
class Job:
    """One run of the sweep: the SLAM command, then the evaluation command (None = no evaluation)."""

    job_id: str
    out_dir: Path
    run_argv: tuple[str, ...]
    eval_argv: tuple[str, ...] | None
    log_dir: Path
    stale_dir: Path
    env: tuple[tuple[str, str], ...] = ()


@dataclass
class JobResult:
    job_id: str
    out_dir: str
    status: Literal["skipped", "ran", "evaluated", "failed"]
    seconds: float = 0.0
    message: str = ""
    moved_to: str | None = None  # where a half-finished folder was moved


# ---------------------------------------------------------------------------------------------------
# Grids.


def format_value(value: Any) -> str:
    """A config value as the text of a `--set KEY=VALUE` override (YAML scalars, flow lists)."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if value is None:
        return "null"
    if isinstance(value, int | float | str):
        return str(value)
    if isinstance(value, list | tuple):
        return yaml.safe_dump(list(value), default_flow_style=True).strip()
    raise GridError(f"override value {value!r} is not a scalar or a list")


def _overrides(data: Any, where: str) -> tuple[tuple[str, Any], ...]:
    if data is None:
        return ()
    if not isinstance(data, dict):
        raise GridError(
            f"{where}: expected a mapping of dotted config keys to values, got {data!r}"
        )
    for key, value in data.items():
        if not isinstance(key, str) or not key:
            raise GridError(f"{where}: override keys must be dotted config keys, got {key!r}")
        if key == "seed":
            raise GridError(f"{where}: 'seed' is the sweep's own axis; use the grid's 'seeds' list")
        format_value(value)
    return tuple(data.items())


def _check_keys(data: dict, allowed: Iterable[str], where: str) -> None:
    allowed = list(allowed)
    for key in data:
        if key not in allowed:
            raise GridError(f"{where}: unknown key {key!r}; valid keys: {', '.join(allowed)}")


def _slug(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9._=-]+", "_", text).strip("_") or "_"


def grid_from_dict(data: dict, source: str, name: str) -> Grid:
    """Validate a grid mapping (see the module docstring); `source` names it in errors."""
    if not isinstance(data, dict):
        raise GridError(f"{source}: a grid must be a mapping, got {type(data).__name__}")
    _check_keys(data, ("name", "configs", "seeds", "set", "variants", "axes"), source)
    scenes = []
    for i, entry in enumerate(data.get("configs") or []):
        where = f"{source}: configs[{i}]"
        if isinstance(entry, str):
            scenes.append(SceneSpec(entry))
        elif isinstance(entry, dict):
            _check_keys(entry, ("config", "set"), where)
            if not isinstance(entry.get("config"), str):
                raise GridError(f"{where}: needs 'config: PATH'")
            scenes.append(SceneSpec(entry["config"], _overrides(entry.get("set"), where)))
        else:
            raise GridError(f"{where}: expected a config path or {{config: PATH, set: {{...}}}}")
    seeds = data.get("seeds", [0])
    if not (isinstance(seeds, list) and seeds and all(type(s) is int for s in seeds)):
        raise GridError(f"{source}: seeds must be a non-empty list of integers, got {seeds!r}")
    variants: list[Variant] = []
    for i, entry in enumerate(data.get("variants") or []):
        where = f"{source}: variants[{i}]"
        if not isinstance(entry, dict) or not isinstance(entry.get("name"), str):
            raise GridError(f"{where}: expected {{name: NAME, set: {{KEY: VALUE, ...}}}}")
        _check_keys(entry, ("name", "set"), where)
        variants.append(Variant(entry["name"], _overrides(entry.get("set"), where)))
    axes = data.get("axes") or {}
    if not isinstance(axes, dict) or not all(isinstance(v, list) and v for v in axes.values()):
        raise GridError(f"{source}: axes must map each config key to a non-empty list of values")
    _overrides({k: v[0] for k, v in axes.items()}, f"{source}: axes")
    if axes:
        keys = list(axes)
        product = [
            Variant(
                ",".join(
                    f"{k.rpartition('.')[2]}={format_value(v)}"
                    for k, v in zip(keys, values, strict=True)
                ),
                tuple(zip(keys, values, strict=True)),
            )
            for values in itertools.product(*(axes[k] for k in keys))
        ]
        variants = (
            [
                Variant(f"{a.name},{b.name}", a.overrides + b.overrides)
                for a in variants
                for b in product
            ]
            if variants
            else product
        )
    slugs = [_slug(v.name) for v in variants]
    dupes = sorted({s for s in slugs if slugs.count(s) > 1})
    if dupes:
        raise GridError(f"{source}: variant names collide as folder names: {', '.join(dupes)}")
    return Grid(
        name=str(data.get("name") or name),
        scenes=tuple(scenes),
        seeds=tuple(seeds),
        common=_overrides(data.get("set"), f"{source}: set"),
        variants=tuple(variants),
    )


def load_grid(spec: str) -> Grid:
    """A built-in grid by name (`canny`, `activation`, `resolution`) or a grid YAML file."""
    if spec in BUILTIN_GRIDS:
        # Built-in grids name configs relative to the repository, wherever the sweep is started.
        data = dict(BUILTIN_GRIDS[spec])
        data["configs"] = [str(REPO_ROOT / c) for c in data["configs"]]
        return grid_from_dict(data, f"built-in grid {spec!r}", spec)
    path = Path(spec)
    if not path.is_file():
        raise GridError(
            f"grid {spec!r} is neither a file nor a built-in grid ({', '.join(BUILTIN_GRIDS)})"
        )
    try:
        data = yaml.safe_load(path.read_text())
    except yaml.YAMLError as e:
        raise GridError(f"{path}: invalid YAML: {e}") from e
    return grid_from_dict(data, str(path), path.stem)


def scene_label(config: str | Path) -> str:
    """`configs/replica/room0.yaml` -> `replica/room0` (the path below the nearest `configs/`)."""
    path = Path(config)
    parts = path.with_suffix("").parts
    if "configs" in parts:
        i = len(parts) - 1 - parts[::-1].index("configs")
        if i < len(parts) - 1:
            return "/".join(parts[i + 1 :])
    return path.stem


def expand_grid(
    grid: Grid,
    output: str | Path,
    *,
    extra_set: Sequence[str] = (),
    preset: str | None = None,
    slam_command: Sequence[str] = SLAM_COMMAND,
    eval_command: Sequence[str] | None = (sys.executable, str(EVAL_SCRIPT)),
    eval_args: Sequence[str] = (),
    threads_per_job: int | None = None,
) -> list[Job]:
    """All jobs of the grid, ordered scene -> variant -> seed.

    extra_set: `KEY=VALUE` overrides (command line) applied after the grid's own, to every run.
    eval_command: the evaluation command prefix (the run folder and eval_args are appended);
    None skips evaluation. threads_per_job sets OMP/MKL thread counts of each job's processes.
    """
    if not grid.scenes:
        raise GridError(
            f"grid {grid.name!r} has no configs (give them in the grid or with --configs)"
        )
    output = Path(output)
    env = ()
    if threads_per_job is not None:
        if threads_per_job < 1:
            raise GridError(f"threads_per_job must be >= 1, got {threads_per_job}")
        n = str(threads_per_job)
        env = (("OMP_NUM_THREADS", n), ("MKL_NUM_THREADS", n))
    variants = grid.variants or (Variant(""),)
    labels = [scene_label(s.config) for s in grid.scenes]
    dupes = sorted({label for label in labels if labels.count(label) > 1})
    if dupes:
        raise GridError(f"grid {grid.name!r}: configs appear more than once: {', '.join(dupes)}")
    jobs = []
    for scene, label in zip(grid.scenes, labels, strict=True):
        for variant in variants:
            for seed in grid.seeds:
                rel = Path(label, _slug(variant.name), f"seed{seed}") if variant.name else None
                rel = rel or Path(label, f"seed{seed}")
                out_dir = output / rel
                sets = [f"seed={seed}"]
                sets += [
                    f"{k}={format_value(v)}"
                    for k, v in grid.common + scene.overrides + variant.overrides
                ]
                sets += list(extra_set)
                run_argv = [*slam_command, scene.config, "--output", str(out_dir)]
                if preset:
                    run_argv += ["--preset", preset]
                for s in sets:
                    run_argv += ["--set", s]
                eval_argv = None
                if eval_command is not None:
                    eval_argv = (*eval_command, str(out_dir), *eval_args)
                jobs.append(
                    Job(
                        job_id=rel.as_posix(),
                        out_dir=out_dir,
                        run_argv=tuple(run_argv),
                        eval_argv=eval_argv,
                        log_dir=output / "_logs",
                        stale_dir=output / "_stale",
                        env=env,
                    )
                )
    return jobs


def validate_grid(grid: Grid, extra_set: Sequence[str] = (), preset: str | None = None) -> None:
    """Load every (config, variant) with its overrides, so a typo fails before any job starts.

    Raises neuv_slam.config.ConfigError (a ValueError) naming the scene, the variant and the key.
    """
    from neuv_slam.config import ConfigError, load_config

    for scene in grid.scenes:
        for variant in grid.variants or (Variant(""),):
            sets = [
                f"{k}={format_value(v)}"
                for k, v in grid.common + scene.overrides + variant.overrides
            ]
            try:
                load_config(scene.config, [f"seed={grid.seeds[0]}", *sets, *extra_set], preset)
            except ConfigError as e:
                where = f"{scene.config}" + (f", variant {variant.name!r}" if variant.name else "")
                raise ConfigError(f"grid {grid.name!r}, {where}: {e}") from e


# ---------------------------------------------------------------------------------------------------
# Resumption and execution.


def _read_metrics(out_dir: Path) -> dict | None:
    try:
        data = json.loads((out_dir / "metrics.json").read_text())
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) else None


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
    log_stem = job.log_dir / _slug(job.job_id.replace("/", "__"))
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
                result.message = (
                    f'run exited 0 but {job.out_dir / "metrics.json"} lacks "complete": true'
                )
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
    """Execute jobs (serially, on a local pool of max_workers, or as Ray tasks); results in job order.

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
