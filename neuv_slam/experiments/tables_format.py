"""The table data model (metric, cell, table) and its Markdown / LaTeX rendering.

Tables are built from run folders by neuv_slam/experiments/tables.py. A cell prints as `mean` or
`mean ± std` (LaTeX `$\\pm$`), `-` when no run has the metric and `n/a` when it was evaluated but
could not be computed; when several variants compete, the strictly best value as printed is bold.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Literal

__all__ = ["Cell", "MetricSpec", "Table", "to_latex", "to_markdown"]


@dataclass(frozen=True)
class MetricSpec:
    """One row of a table: what it reads from metrics.json and how it prints."""

    label: str  # row label, with its unit
    path: str  # dotted key in metrics.json
    better: Literal["lower", "higher"]
    digits: int


@dataclass
class Cell:
    """Statistics of one metric over the seeds of one (variant, scene); mean None = no value."""

    mean: float | None = None
    std: float | None = None
    n: int = 0
    unavailable: bool = False  # the metric was evaluated but could not be computed (null)


@dataclass
class Table:
    """One table of one dataset: a row group per variant, a row per metric, a cell per column."""

    key: str
    title: str
    dataset: str
    columns: list[str]
    # (variant label, [(metric spec, cells aligned with columns)])
    groups: list[tuple[str, list[tuple[MetricSpec, list[Cell]]]]]
    notes: list[str] = field(default_factory=list)


def _winner(values: list[tuple[float, int]], m: MetricSpec) -> int | None:
    """Index of the strictly best value as printed (None for fewer than two values or a tie)."""
    if len(values) < 2:
        return None
    ranked = sorted(((round(v, m.digits), i) for v, i in values), reverse=m.better == "higher")
    return None if ranked[0][0] == ranked[1][0] else ranked[0][1]


def _best(table: Table) -> set[tuple[int, int, int]]:
    """(group, row, column) of the best value per metric and column, when variants compete."""
    best: set[tuple[int, int, int]] = set()
    if table.key == "ablation":
        for ri, (m, cells) in enumerate(table.groups[0][1]):
            win = _winner([(c.mean, ci) for ci, c in enumerate(cells) if c.mean is not None], m)
            if win is not None:
                best.add((0, ri, win))
        return best
    if len(table.groups) < 2:
        return best
    for ri in range(len(table.groups[0][1])):
        m = table.groups[0][1][ri][0]
        for ci in range(len(table.columns)):
            vals = [
                (g[1][ri][1][ci].mean, gi)
                for gi, g in enumerate(table.groups)
                if g[1][ri][1][ci].mean is not None
            ]
            win = _winner(vals, m)
            if win is not None:
                best.add((win, ri, ci))
    return best


def _text(cell: Cell, digits: int, pm: str) -> str:
    if cell.mean is None:
        return "n/a" if cell.unavailable else "-"
    out = f"{cell.mean:.{digits}f}"
    return out + (f" {pm} {cell.std:.{digits}f}" if cell.std is not None else "")


def _arrow(m: MetricSpec, latex: bool) -> str:
    if latex:
        return r"$\downarrow$" if m.better == "lower" else r"$\uparrow$"
    return "↓" if m.better == "lower" else "↑"


def _rows(table: Table, latex: bool):
    """(group label or "", metric spec, cell texts) per row, best values in bold."""
    best = _best(table)
    for gi, (label, rows) in enumerate(table.groups):
        for ri, (m, cells) in enumerate(rows):
            texts = []
            for ci, c in enumerate(cells):
                t = _text(c, m.digits, r"$\pm$" if latex else "±")
                if (gi, ri, ci) in best:
                    t = rf"\textbf{{{t}}}" if latex else f"**{t}**"
                texts.append(t)
            yield (label if ri == 0 else ""), m, texts


def to_markdown(tables: Sequence[Table]) -> str:
    """All tables as Markdown sections (`### <title>: <dataset>`), notes as a list under each."""
    out: list[str] = []
    for t in tables:
        first = "Scenes" if t.key == "ablation" else "Method"
        out += [f"### {t.title}: {t.dataset}", ""]
        out.append("| " + " | ".join([first, "Metric", *t.columns]) + " |")
        out.append("|" + "---|---|" + "---:|" * len(t.columns))
        for label, m, texts in _rows(t, latex=False):
            out.append("| " + " | ".join([label, f"{m.label} {_arrow(m, False)}", *texts]) + " |")
        out += ["", *[f"- {n}" for n in t.notes], ""]
    return "\n".join(out)


def _tex_escape(text: str) -> str:
    for a, b in (
        ("\\", r"\textbackslash{}"),
        ("&", r"\&"),
        ("%", r"\%"),
        ("_", r"\_"),
        ("#", r"\#"),
    ):
        text = text.replace(a, b)
    return text.replace("<", r"\textless{}").replace("±", r"$\pm$")


def to_latex(tables: Sequence[Table]) -> str:
    """All tables as booktabs `table` environments; notes as LaTeX comments under each."""
    out: list[str] = []
    for t in tables:
        first = "Scenes" if t.key == "ablation" else "Method"
        cols = [first, "Metric", *t.columns]
        out += [
            r"\begin{table}[t]",
            r"\centering",
            rf"\caption{{{_tex_escape(t.title)}: {_tex_escape(t.dataset)}}}",
            r"\begin{tabular}{ll" + "r" * len(t.columns) + "}",
            r"\toprule",
            " & ".join(_tex_escape(c) for c in cols) + r" \\",
            r"\midrule",
        ]
        for i, (label, m, texts) in enumerate(_rows(t, latex=True)):
            if label and i:
                out.append(r"\midrule")
            metric = f"{_tex_escape(m.label)} {_arrow(m, True)}"
            out.append(" & ".join([_tex_escape(label), metric, *texts]) + r" \\")
        out += [r"\bottomrule", r"\end{tabular}"]
        out += [f"% {n}" for n in t.notes]
        out += [r"\end{table}", ""]
    return "\n".join(out)
