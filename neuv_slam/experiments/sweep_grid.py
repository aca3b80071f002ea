"""Sweep grids: config overrides over scenes (configs) and seeds, expanded into jobs.

A grid is a mapping (a YAML file or one of `BUILTIN_GRIDS`, the paper's ablations)::

    name: canny                              # label of the sweep (default: the file's stem)
    configs:                                 # scenes; a path or {config: PATH, set: {...}}
      - configs/replica/room0.yaml
    seeds: [0, 1, 2, 3, 4]                   # default [0]
    set: {data.downscale: 2}                 # overrides applied to every run
    variants:                                # explicit named override sets ...
      - {name: "30:60", set: {map.canny_low: 30, map.canny_high: 60}}
    axes:                                    # ... and/or a cartesian product of values per key
      field.sdf_activation: [post, pre, none]

Each job is one (config, variant, seed): `python -m neuv_slam.run CONFIG --output DIR --set seed=K
--set KEY=VALUE ...`, then `scripts/eval_run.py DIR`. Run folders are
`<output>/<scene>/<variant>/seed<K>`, where `<scene>` is the config path below its `configs/`
folder without `.yaml` (e.g. `replica/room0`) and `<variant>` is left out without variants.
Running the jobs (resumably, locally or on Ray) is neuv_slam/experiments/sweep.py.
"""

from __future__ import annotations

import itertools
import re
import sys
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

__all__ = [
    "BUILTIN_GRIDS",
    "EVAL_SCRIPT",
    "SLAM_COMMAND",
    "Grid",
    "GridError",
    "Job",
    "SceneSpec",
    "Variant",
    "expand_grid",
    "format_value",
    "grid_from_dict",
    "load_grid",
    "scene_label",
    "slug",
    "validate_grid",
]

REPO_ROOT = Path(__file__).resolve().parents[2]
EVAL_SCRIPT = REPO_ROOT / "scripts" / "eval_run.py"
SLAM_COMMAND = (sys.executable, "-m", "neuv_slam.run")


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
            {
                "name": "single0.1",
                # the mesh lattice (voxel_size / 2 = 5 cm) is not a multiple of the default 2 cm
                "set": {"map.voxel_size": 0.1, "map.multires": False, "output.mesh_spacing": 0.025},
            },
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
    """A validated grid (see the module docstring)."""

    name: str
    scenes: tuple[SceneSpec, ...]
    seeds: tuple[int, ...]
    common: tuple[tuple[str, Any], ...]
    variants: tuple[Variant, ...]  # () = one unnamed variant without overrides


@dataclass(frozen=True)
class Job:
    """One run of the sweep: the SLAM command, then the evaluation command (None = none)."""

    job_id: str
    out_dir: Path
    run_argv: tuple[str, ...]
    eval_argv: tuple[str, ...] | None
    log_dir: Path
    stale_dir: Path
    env: tuple[tuple[str, str], ...] = ()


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


def slug(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9._=-]+", "_", text).strip("_") or "_"


def _scenes(data: dict, source: str) -> list[SceneSpec]:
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
    return scenes


def _variants(data: dict, source: str) -> list[Variant]:
    """The named variants, each combined with every point of the axes' product (if any)."""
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
    if not axes:
        return variants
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
    if not variants:
        return product
    return [
        Variant(f"{a.name},{b.name}", a.overrides + b.overrides) for a in variants for b in product
    ]


def grid_from_dict(data: dict, source: str, name: str) -> Grid:
    """Validate a grid mapping (see the module docstring); `source` names it in errors."""
    if not isinstance(data, dict):
        raise GridError(f"{source}: a grid must be a mapping, got {type(data).__name__}")
    _check_keys(data, ("name", "configs", "seeds", "set", "variants", "axes"), source)
    scenes = _scenes(data, source)
    seeds = data.get("seeds", [0])
    if not (isinstance(seeds, list) and seeds and all(type(s) is int for s in seeds)):
        raise GridError(f"{source}: seeds must be a non-empty list of integers, got {seeds!r}")
    variants = _variants(data, source)
    slugs = [slug(v.name) for v in variants]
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


def _sets(grid: Grid, scene: SceneSpec, variant: Variant) -> list[str]:
    """`KEY=VALUE` overrides of one run, in order: grid-wide, per config, per variant."""
    return [f"{k}={format_value(v)}" for k, v in grid.common + scene.overrides + variant.overrides]


def _thread_env(threads_per_job: int | None) -> tuple[tuple[str, str], ...]:
    if threads_per_job is None:
        return ()
    if threads_per_job < 1:
        raise GridError(f"threads_per_job must be >= 1, got {threads_per_job}")
    n = str(threads_per_job)
    return (("OMP_NUM_THREADS", n), ("MKL_NUM_THREADS", n))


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
    env = _thread_env(threads_per_job)
    variants = grid.variants or (Variant(""),)
    labels = [scene_label(s.config) for s in grid.scenes]
    dupes = sorted({label for label in labels if labels.count(label) > 1})
    if dupes:
        raise GridError(f"grid {grid.name!r}: configs appear more than once: {', '.join(dupes)}")
    jobs = []
    for scene, label in zip(grid.scenes, labels, strict=True):
        for variant in variants:
            for seed in grid.seeds:
                parts = (label, slug(variant.name)) if variant.name else (label,)
                rel = Path(*parts, f"seed{seed}")
                out_dir = output / rel
                sets = [f"seed={seed}", *_sets(grid, scene, variant), *extra_set]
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
            sets = [f"seed={grid.seeds[0]}", *_sets(grid, scene, variant), *extra_set]
            try:
                load_config(scene.config, sets, preset)
            except ConfigError as e:
                where = f"{scene.config}" + (f", variant {variant.name!r}" if variant.name else "")
                raise ConfigError(f"grid {grid.name!r}, {where}: {e}") from e
