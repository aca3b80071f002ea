"""Run folders read for tables: each one's identity (dataset, scene, seed, commit), its flattened
config and its metrics (file names: neuv_slam/runs/folder.py)."""

from __future__ import annotations

import json
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

from neuv_slam.runs.folder import CONFIG, METRICS

__all__ = ["RunRecord", "discover_runs", "load_run"]


@dataclass
class RunRecord:
    """One run folder: identity, flattened config (dotted keys) and metrics."""

    run_dir: Path
    dataset: str
    scene: str
    seed: int
    commit: str
    config: dict[str, Any]
    metrics: dict[str, Any]


def _flatten(data: dict, prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in data.items():
        if isinstance(value, dict) and value:
            out.update(_flatten(value, f"{prefix}{key}."))
        else:
            out[f"{prefix}{key}"] = value
    return out


def _read(path: Path, parse) -> Any:
    if not path.is_file():
        raise ValueError(f"{path.parent}: not a run folder, {path.name} is missing")
    try:
        data = parse(path.read_text())
    except (ValueError, yaml.YAMLError) as e:
        raise ValueError(f"{path}: cannot parse: {e}") from e
    if not isinstance(data, dict):
        raise ValueError(f"{path}: expected a mapping at the top level")
    return data


def load_run(run_dir: str | Path, require_complete: bool = True) -> RunRecord:
    """Read one run folder; ValueError naming the file for a missing/invalid file or key."""
    run_dir = Path(run_dir)
    config = _flatten(_read(run_dir / CONFIG, yaml.safe_load))
    metrics = _read(run_dir / METRICS, json.loads)
    if require_complete and metrics.get("complete") is not True:
        raise ValueError(
            f'{run_dir / METRICS}: the run is not complete (no "complete": true); '
            "finish or re-run it, or pass --skip-incomplete"
        )
    for key, kind in (("data.dataset", str), ("name", str), ("seed", int)):
        if not isinstance(config.get(key), kind):
            raise ValueError(f"{run_dir / CONFIG}: key {key!r} missing or not a {kind.__name__}")
    return RunRecord(
        run_dir=run_dir,
        dataset=config["data.dataset"],
        scene=config["name"],
        seed=config["seed"],
        commit=str(config.get("_run.git_commit", "unknown")),
        config=config,
        metrics=metrics,
    )


def discover_runs(paths: Iterable[str | Path]) -> list[Path]:
    """Run folders among `paths`: each is a run folder (holds metrics.json) or is searched below.

    The search skips folders whose name starts with `_` or `.` (sweep logs, moved-aside runs).
    """
    found: list[Path] = []
    for p in map(Path, paths):
        if (p / METRICS).is_file():
            found.append(p)
            continue
        if not p.is_dir():
            raise ValueError(f"{p}: neither a run folder nor a directory")
        for metrics in sorted(p.rglob(METRICS)):
            rel = metrics.parent.relative_to(p).parts
            if not any(part.startswith(("_", ".")) for part in rel):
                found.append(metrics.parent)
    return sorted(dict.fromkeys(found))
