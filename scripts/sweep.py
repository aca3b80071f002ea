#!/usr/bin/env python
"""Run a grid of config overrides over scenes and seeds, resumably, locally or on Ray; then tables.

    python scripts/sweep.py --grid canny --seeds 0 1 2 3 4 --jobs 2
    python scripts/sweep.py --grid my_grid.yaml --ray auto --gpus-per-job 1
    python scripts/sweep.py --configs configs/tum/fr1_xyz.yaml --seeds 0 1 2 --output outputs

Built-in grids (the paper's ablations): canny (8 Canny threshold pairs on Replica room0),
activation (SDF post/pre/none on the 8 Replica scenes), resolution (multires 0.2 vs single 0.1 vs
single 0.2 on the 8 Replica scenes). The grid file format, the folder layout and the resumption
rules are described in neuv_slam/experiments/sweep.py. Without --grid, the configs are run as they are
(N seeds each), which is what scripts/run_{replica,scannet,tum}.sh do.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import shlex
import sys
from pathlib import Path

from neuv_slam.experiments import tables
from neuv_slam.experiments.sweep import (
    BUILTIN_GRIDS,
    EVAL_SCRIPT,
    Grid,
    SceneSpec,
    expand_grid,
    load_grid,
    results_to_json,
    run_jobs,
    run_state,
    validate_grid,
)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--grid", help=f"grid YAML file or built-in name ({', '.join(BUILTIN_GRIDS)})")
    p.add_argument("--configs", nargs="+", metavar="CONFIG", help="scenes (replace the grid's)")
    p.add_argument("--seeds", nargs="+", type=int, metavar="K", help="seeds (replace the grid's)")
    p.add_argument(
        "--output", help="root of the run folders (default outputs/sweeps/<grid>, or outputs)"
    )
    p.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override for every run, after the grid's (repeatable)",
    )
    p.add_argument("--preset", help="config preset for every run (configs/presets/NAME.yaml)")
    p.add_argument("--jobs", type=int, default=1, help="runs in parallel on this machine")
    p.add_argument("--threads-per-job", type=int, help="OMP/MKL threads of each run")
    p.add_argument(
        "--ray",
        metavar="ADDRESS",
        help="run each job as a Ray task: 'local' starts Ray here, else ray.init(address=ADDRESS) "
        "(e.g. auto, ray://head:10001); needs a shared file system for --output",
    )
    p.add_argument("--cpus-per-job", type=float, default=1.0, help="Ray CPUs reserved per job")
    p.add_argument("--gpus-per-job", type=float, default=0.0, help="Ray GPUs reserved per job")
    p.add_argument("--no-eval", action="store_true", help="do not run scripts/eval_run.py")
    p.add_argument(
        "--eval-args", default="", help="extra eval_run.py arguments, one string: '--every 10'"
    )
    p.add_argument("--tables", metavar="DIR", help="write the tables of the sweep's runs to DIR")
    p.add_argument("--dry-run", action="store_true", help="list the jobs and their state only")
    return p


def _grid(args: argparse.Namespace) -> Grid:
    if args.grid:
        grid = load_grid(args.grid)
    elif args.configs:
        grid = Grid("runs", (), (0,), (), ())
    else:
        raise ValueError("give --grid GRID and/or --configs CONFIG ...")
    if args.configs:
        grid = dataclasses.replace(grid, scenes=tuple(SceneSpec(c) for c in args.configs))
    if args.seeds:
        grid = dataclasses.replace(grid, seeds=tuple(args.seeds))
    for scene in grid.scenes:
        if not Path(scene.config).is_file():
            raise ValueError(f"config file not found: {scene.config}")
    return grid


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        grid = _grid(args)
        validate_grid(grid, args.overrides, args.preset)
        output = Path(
            args.output or ("outputs" if not args.grid else f"outputs/sweeps/{grid.name}")
        )
        jobs = expand_grid(
            grid,
            output,
            extra_set=args.overrides,
            preset=args.preset,
            eval_command=None if args.no_eval else (sys.executable, str(EVAL_SCRIPT)),
            eval_args=shlex.split(args.eval_args),
            threads_per_job=args.threads_per_job,
        )
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(f"sweep {grid.name!r}: {len(jobs)} jobs -> {output}")
    if args.dry_run:
        for job in jobs:
            state = run_state(job.out_dir, need_eval=job.eval_argv is not None)
            print(f"  [{state:>10}] {job.job_id}\n      {shlex.join(job.run_argv)}")
        return 0

    def report(r) -> None:
        print(
            f"  {r.status:>9}  {r.job_id}  ({r.seconds:.0f} s)"
            + (f"  {r.message}" if r.message else "")
        )

    results = run_jobs(
        jobs,
        max_workers=args.jobs,
        ray_address=args.ray,
        cpus_per_job=args.cpus_per_job,
        gpus_per_job=args.gpus_per_job,
        on_result=report,
    )
    (output / "_logs").mkdir(parents=True, exist_ok=True)
    summary = output / "_logs" / "summary.json"
    summary.write_text(json.dumps(results_to_json(results), indent=1) + "\n")
    failed = [r for r in results if r.status == "failed"]
    counts = {s: sum(r.status == s for r in results) for s in ("ran", "evaluated", "skipped")}
    print(f"done: {counts}, {len(failed)} failed; summary in {summary}")
    if args.tables:
        done = [j.out_dir for j in jobs if run_state(j.out_dir, need_eval=False) == "done"]
        records = [tables.load_run(d) for d in done]
        if records:
            built = tables.build_tables(records)
            out = Path(args.tables)
            out.mkdir(parents=True, exist_ok=True)
            (out / "tables.md").write_text(tables.to_markdown(built))
            (out / "tables.tex").write_text(tables.to_latex(built))
            print(f"tables of {len(records)} runs in {out}/tables.{{md,tex}}")
    else:
        print(f"tables: python scripts/make_tables.py {output} --out {output}/tables")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
