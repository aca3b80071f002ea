"""Profile tracking and mapping iterations with torch.profiler: which operators take the time.

    OMP_NUM_THREADS=1 python scripts/profile_iter.py configs/tum/fr1_xyz.yaml \
        --set data.root=../shared/data/tum_fr1_xyz_first150 [--frames 8] [--iters 10] [--top 15]

The system processes `--frames` frames as a run would (the map the iterations see), then one more
frame is tracked and mapped with `--iters` iterations each under the profiler. Printed: per stage,
milliseconds per iteration and the operators by self CPU time (totals over the iterations), as a
Markdown table for docs/results.md.
"""

from __future__ import annotations

import argparse
import time

import torch
from torch.profiler import ProfilerActivity, profile

from neuv_slam.config import load_config
from neuv_slam.datasets import make_dataset
from neuv_slam.metrics.timing import cpu_model
from neuv_slam.run import add_config_options
from neuv_slam.slam.system import SlamSystem


def _table(prof, iters: int, top: int) -> str:
    events = sorted(prof.key_averages(), key=lambda e: e.self_cpu_time_total, reverse=True)
    total = sum(e.self_cpu_time_total for e in events)
    rows = ["| operator | calls / iter | self CPU ms / iter | share |", "|---|---|---|---|"]
    for e in events[:top]:
        rows.append(
            f"| `{e.key}` | {e.count / iters:.0f} | {e.self_cpu_time_total / 1e3 / iters:.2f} | "
            f"{100 * e.self_cpu_time_total / total:.1f} % |"
        )
    n_ops = sum(e.count for e in events) / iters
    rows.append(
        f"| all {len(events)} operators | {n_ops:.0f} | {total / 1e3 / iters:.2f} | 100 % |"
    )
    return "\n".join(rows)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("config")
    add_config_options(parser)
    parser.add_argument("--frames", type=int, default=8, help="frames processed before profiling")
    parser.add_argument("--iters", type=int, default=10, help="iterations profiled per stage")
    parser.add_argument("--top", type=int, default=15, help="operators listed per stage")
    args = parser.parse_args()
    sets = [*args.overrides, f"data.max_frames={args.frames + 1}"]
    cfg = load_config(args.config, sets, args.preset)
    ds = make_dataset(cfg.data)
    system = SlamSystem(cfg, cfg.device)
    for i in range(args.frames):
        system.process(ds[i])
    cfg.tracking.iters = cfg.mapping.iters = args.iters
    cfg.tracking.early_stop = 0.0  # every iteration runs
    fd = system.to_device(ds[args.frames])
    print(f"{cpu_model()}, torch {torch.__version__}, {torch.get_num_threads()} thread(s)")
    for stage in ("tracking", "mapping"):
        with profile(activities=[ProfilerActivity.CPU]) as prof:
            t0 = time.perf_counter()
            if stage == "tracking":
                res = system.track(fd)
            else:
                system.map(fd, res.c2w)
            wall = (time.perf_counter() - t0) * 1000 / args.iters
        print(
            f"\n{stage}: {wall:.1f} ms per iteration (under the profiler), {args.iters} iterations"
        )
        print(_table(prof, args.iters, args.top))


if __name__ == "__main__":
    main()
