"""The paper's tables from run folders: per-scene means (and std) over seeds, as Markdown and LaTeX.

A run folder (issue 4's contract) holds `config.yaml` (the resolved config, run metadata under
`_run`) and `metrics.json`. Runs are grouped by dataset (`data.dataset`), then by *variant*, then by scene
(`name`): the variant of a run is the set of config values that differ between the runs of its
dataset (seed, name, paths and run metadata excepted, see `IGNORED_KEYS`), so an ablation sweep's
runs fall into one group per setting without being told which key was varied. Every table has one
row group per variant and one row per metric, one column per scene plus `Avg.` (the mean of the
per-scene means, given only when every scene has a value). A cell is the mean over seeds, with the
sample standard deviation when there are several. Missing metrics show as `-`, metrics the
evaluation could not compute (e.g. LPIPS without its weights, stored as null) as `n/a`.
Each table lists the protocols its numbers were measured with, as recorded in metrics.json.
"""

from __future__ import annotations

import json
import math
import statistics
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any, Literal

from neuv_slam.experiments.records import RunRecord, discover_runs, load_run
from neuv_slam.experiments.tables_format import Cell, MetricSpec, Table, to_latex, to_markdown

__all__ = [
    "IGNORED_KEYS",
    "TABLES",
    "Cell",
    "MetricSpec",
    "RunRecord",
    "Table",
    "TableSpec",
    "build_tables",
    "discover_runs",
    "load_run",
    "to_latex",
    "to_markdown",
]

# Config keys that never define a variant (dotted; a trailing ".*" matches a whole section).
IGNORED_KEYS = (
    "seed",
    "name",
    "data.root",
    "output.dir",
    "eval.gt_mesh",
    "data.prefetch",
    "_run.*",
)
SCENE_ORDER = {
    "replica": ["room0", "room1", "room2", "office0", "office1", "office2", "office3", "office4"],
    "scannet": [f"scene{s}" for s in ("0000", "0059", "0106", "0169", "0181", "0207")],
    "tum": ["fr1_xyz", "fr1_desk", "fr2_xyz", "fr3_office"],
}


@dataclass(frozen=True)
class TableSpec:
    key: str
    title: str
    metrics: tuple[MetricSpec, ...]
    protocol: str | None = None  # dotted key of the protocol text in metrics.json


def _m(label: str, path: str, better: Literal["lower", "higher"], digits: int) -> MetricSpec:
    return MetricSpec(label, path, better, digits)


TABLES = (
    TableSpec(
        "tracking",
        "Tracking (ATE)",
        (
            _m("RMSE [cm]", "ate.rmse_cm", "lower", 2),
            _m("Mean [cm]", "ate.mean_cm", "lower", 2),
            _m("Median [cm]", "ate.median_cm", "lower", 2),
        ),
        "ate.protocol",
    ),
    TableSpec(
        "reconstruction",
        "Reconstruction",
        (
            _m("Acc. [cm]", "reconstruction.acc_cm", "lower", 2),
            _m("Comp. [cm]", "reconstruction.comp_cm", "lower", 2),
            _m("Comp. Ratio [<5cm %]", "reconstruction.comp_ratio_pct", "higher", 2),
        ),
        "reconstruction.protocol",
    ),
    TableSpec(
        "rendering",
        "Rendering",
        (
            _m("PSNR [dB]", "rendering.psnr", "higher", 2),
            _m("SSIM", "rendering.ssim", "higher", 3),
            _m("MS-SSIM", "rendering.ms_ssim", "higher", 3),
            _m("LPIPS", "rendering.lpips", "lower", 3),
            _m("Depth L1 [cm]", "rendering.depth_l1_cm", "lower", 2),
        ),
        "rendering.protocol",
    ),
    TableSpec(
        "same_volume",
        "Rendering under the same training volume",
        (_m("PSNR [dB]", "same_volume.psnr", "higher", 2),),
        "same_volume.protocol",
    ),
    TableSpec(
        "timing",
        "Time per iteration",
        (
            _m("Tracking [ms]", "timing.tracking_ms_per_iter", "lower", 1),
            _m("Mapping [ms]", "timing.mapping_ms_per_iter", "lower", 1),
            _m("FPS", "timing.fps", "higher", 2),
        ),
        "timing.protocol",
    ),
    TableSpec(
        "memory",
        "Memory",
        (
            _m("Decoder [MB]", "memory.decoder_mb", "lower", 3),
            _m("Embedding [MB]", "memory.embedding_mb", "lower", 3),
        ),
        "memory.protocol",
    ),
)
ABLATION_METRICS = tuple(
    m
    for t in TABLES
    if t.key in ("tracking", "reconstruction", "rendering", "timing", "memory")
    for m in t.metrics
)


# ---------------------------------------------------------------------------------------------------
# Grouping and statistics.


def _ignored(key: str, ignore: Sequence[str]) -> bool:
    return any(key == i or (i.endswith(".*") and key.startswith(i[:-1])) for i in ignore)


def _fmt_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float) and value.is_integer():
        return str(int(value))  # Canny thresholds are floats in the schema: 30, not 30.0
    return "-" if value is None else str(value)


def _variants(records: Sequence[RunRecord], ignore: Sequence[str]) -> tuple[list[str], list[str]]:
    """(varied keys in config order, variant label per record)."""
    keys: dict[str, None] = {}
    for r in records:
        keys.update(dict.fromkeys(r.config))
    varied = [
        k
        for k in keys
        if not _ignored(k, ignore)
        and len({json.dumps(r.config.get(k), sort_keys=True) for r in records}) > 1
    ]
    short = [k.rpartition(".")[2] for k in varied]
    names = [s if short.count(s) == 1 else k for s, k in zip(short, varied, strict=True)]
    labels = [
        ", ".join(f"{n}={_fmt_value(r.config.get(k))}" for n, k in zip(names, varied, strict=True))
        for r in records
    ]
    return varied, labels


def _get(metrics: dict, path: str) -> tuple[bool, Any]:
    node: Any = metrics
    for part in path.split("."):
        if not isinstance(node, dict) or part not in node:
            return False, None
        node = node[part]
    return True, node


def _cell(records: Sequence[RunRecord], path: str) -> Cell:
    values, unavailable = [], False
    for r in records:
        present, v = _get(r.metrics, path)
        if not present:
            continue
        if v is None:
            unavailable = True
            continue
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
            raise ValueError(f"{r.run_dir / 'metrics.json'}: {path} = {v!r} is not a finite number")
        values.append(float(v))
    if not values:
        return Cell(unavailable=unavailable)
    std = statistics.stdev(values) if len(values) > 1 else None
    return Cell(statistics.fmean(values), std, len(values))


def _scene_order(dataset: str, scenes: Iterable[str]) -> list[str]:
    known = SCENE_ORDER.get(dataset, [])
    return sorted(set(scenes), key=lambda s: (known.index(s) if s in known else len(known), s))


def _value_key(text: str) -> tuple:
    """Sort key of a variant label: numbers numerically, words alphabetically."""
    parts = []
    for token in text.replace(",", " ").replace("=", " ").split():
        try:
            parts.append((0, float(token), ""))
        except ValueError:
            parts.append((1, 0.0, token))
    return tuple(parts)


def _protocol_notes(cells: dict[tuple[str, str], list[RunRecord]], path: str | None) -> list[str]:
    if path is None:
        return []
    by_text: dict[str, list[str]] = {}
    for (variant, scene), records in cells.items():
        for r in records:
            present, text = _get(r.metrics, path)
            if present and text is not None:
                where = f"{scene}" + (f" ({variant})" if variant else "")
                by_text.setdefault(
                    text if isinstance(text, str) else json.dumps(text, sort_keys=True), []
                ).append(where)
    if len(by_text) == 1:
        return [f"Protocol: {next(iter(by_text))}"]
    return [
        f"Protocol for {', '.join(dict.fromkeys(wheres))}: {text}"
        for text, wheres in sorted(by_text.items(), key=lambda kv: kv[1])
    ]


def build_tables(
    records: Sequence[RunRecord], ignore: Sequence[str] = IGNORED_KEYS, method: str = "Ours"
) -> list[Table]:
    """All tables with at least one value, per dataset (see the module docstring)."""
    tables: list[Table] = []
    for dataset in sorted({r.dataset for r in records}):
        runs = [r for r in records if r.dataset == dataset]
        varied, labels = _variants(runs, ignore)
        cells: dict[tuple[str, str], list[RunRecord]] = {}
        for r, label in zip(runs, labels, strict=True):
            group = cells.setdefault((label, r.scene), [])
            clash = [o for o in group if o.seed == r.seed]
            if clash:
                raise ValueError(
                    f"{clash[0].run_dir} and {r.run_dir}: same dataset, scene, settings and seed "
                    f"{r.seed}; remove one (a repeat needs its own seed)"
                )
            group.append(r)
        scenes = _scene_order(dataset, (s for _, s in cells))
        variants = sorted(set(labels), key=_value_key)
        n_seeds = sorted({len(v) for v in cells.values()})
        seeds_note = (
            (
                f"Mean over {n_seeds[0]} seed(s) per cell"
                if len(n_seeds) == 1
                else f"Mean over {n_seeds[0]}-{n_seeds[-1]} seeds per cell"
            )
            + (" (± sample std)" if n_seeds[-1] > 1 else "")
            + "; Avg. = mean of the scene means."
        )
        varied_note = [f"Variants differ in: {', '.join(varied)}."] if varied else []
        devices = sorted({_fmt_value(r.config.get("device")) for r in runs})
        commits = sorted({r.commit for r in runs})
        for spec in TABLES:
            groups = []
            for variant in variants:
                rows = []
                for m in spec.metrics:
                    row = [_cell(cells.get((variant, s), []), m.path) for s in scenes]
                    rows.append((m, [*row, _average(row)]))
                groups.append((variant or method, rows))
            if not any(
                c.mean is not None or c.unavailable
                for _, rs in groups
                for _, row in rs
                for c in row
            ):
                continue
            notes = [seeds_note, *varied_note, *_protocol_notes(cells, spec.protocol)]
            if spec.key == "timing":
                notes.append(f"Device: {', '.join(devices)}.")
            notes.append(f"Commit: {', '.join(commits)}.")
            tables.append(Table(spec.key, spec.title, dataset, [*scenes, "Avg."], groups, notes))
        if len(variants) > 1:
            tables.append(_ablation_table(dataset, variants, scenes, cells, varied, seeds_note))
    return tables


def _average(row: Sequence[Cell]) -> Cell:
    if not row or any(c.mean is None for c in row):
        return Cell(unavailable=bool(row) and all(c.unavailable for c in row))
    return Cell(statistics.fmean(c.mean for c in row), None, len(row))


def _ablation_table(
    dataset: str,
    variants: list[str],
    scenes: list[str],
    cells: dict[tuple[str, str], list[RunRecord]],
    varied: list[str],
    seeds_note: str,
) -> Table:
    """One column per variant (as the paper's Canny table): single scene = that scene's cell,
    several scenes = the Avg. over them."""
    rows = []
    for m in ABLATION_METRICS:
        per_variant = []
        for v in variants:
            row = [_cell(cells.get((v, s), []), m.path) for s in scenes]
            per_variant.append(row[0] if len(scenes) == 1 else _average(row))
        if any(c.mean is not None for c in per_variant):
            rows.append((m, per_variant))
    where = scenes[0] if len(scenes) == 1 else f"Avg. over {', '.join(scenes)}"
    return Table(
        "ablation",
        f"Ablation over {', '.join(varied)}",
        dataset,
        variants,
        [(where, rows)],
        [seeds_note],
    )
