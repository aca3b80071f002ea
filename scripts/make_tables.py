#!/usr/bin/env python
"""Collect run folders into the paper's tables (Markdown + LaTeX), mean (± std) over seeds.

    python scripts/make_tables.py outputs/replica outputs/sweeps/canny --out docs/tables

Each RUN_DIR is a run folder (config.yaml + metrics.json) or a folder searched for them (skipping
`_logs`, `_stale` and other `_`/`.` folders). Writes OUT/tables.md, OUT/tables.tex and
OUT/tables.json (the cell statistics). The grouping rules are in neuv_slam/experiments/tables.py.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

from neuv_slam.experiments.tables import (
    IGNORED_KEYS,
    build_tables,
    discover_runs,
    load_run,
    to_latex,
    to_markdown,
)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("run_dirs", nargs="+", metavar="RUN_DIR", help="run folders or their roots")
    parser.add_argument("--out", default="docs/tables", help="output folder (default docs/tables)")
    parser.add_argument(
        "--ignore-key",
        action="append",
        default=[],
        metavar="KEY",
        help="config key (dotted; 'section.*' for a section) that must not split runs into variants "
        f"in addition to {', '.join(IGNORED_KEYS)} (repeatable)",
    )
    parser.add_argument(
        "--skip-incomplete",
        action="store_true",
        help='leave out runs whose metrics.json lacks "complete": true (default: error)',
    )
    parser.add_argument("--method", default="Ours", help="row label when runs have one setting")
    args = parser.parse_args(argv)

    try:
        records = []
        for run_dir in discover_runs(args.run_dirs):
            record = load_run(run_dir, require_complete=not args.skip_incomplete)
            if record.metrics.get("complete") is True:
                records.append(record)
            else:
                print(f"skipped (incomplete): {run_dir}", file=sys.stderr)
        if not records:
            raise ValueError(f"no run folders found in {', '.join(args.run_dirs)}")
        tables = build_tables(records, (*IGNORED_KEYS, *args.ignore_key), args.method)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "tables.md").write_text(to_markdown(tables))
    (out / "tables.tex").write_text(to_latex(tables))
    data = {
        "runs": [str(r.run_dir) for r in records],
        "tables": [dataclasses.asdict(t) for t in tables],
    }
    (out / "tables.json").write_text(json.dumps(data, indent=1) + "\n")
    print(f"{len(records)} runs -> {len(tables)} tables in {out}/tables.{{md,tex,json}}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
