"""Run a config for N frames and write its timing and memory figures as JSON.

    python scripts/bench_slam.py configs/tum/fr1_xyz.yaml --frames 144 --preset fast \
        --set data.root=../shared/data/tum_fr1_xyz_first150 --out bench_slam.json [--device cuda]

Several configurations can be compared in one process run (`--variant NAME:KEY=VALUE,KEY=VALUE`), so
their timings are measured under the same machine load; compare them as ratios.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
from pathlib import Path

import torch

from neuv_slam.config import load_config
from neuv_slam.datasets import make_dataset
from neuv_slam.metrics.timing import cpu_model
from neuv_slam.runs.runner import run_slam


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("config")
    parser.add_argument("--frames", type=int, default=-1, help="frames to process (-1 = all)")
    parser.add_argument("--preset", default=None)
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    parser.add_argument(
        "--variant",
        action="append",
        default=[],
        metavar="NAME:KEY=VALUE,...",
        help="an extra configuration, measured after the base one",
    )
    parser.add_argument("--threads", type=int, default=0, help="torch threads (0 = torch default)")
    parser.add_argument(
        "--device", default=None, help="compute device for every run (cpu, cuda, cuda:N)"
    )
    parser.add_argument("--out", default="bench_slam.json")
    args = parser.parse_args()
    if args.threads > 0:
        torch.set_num_threads(args.threads)

    variants = [("base", [])]
    for v in args.variant:
        name, _, sets = v.partition(":")
        variants.append((name, [s for s in sets.split(",") if s]))
    results = []
    for name, extra in variants:
        device = [f"device={args.device}"] if args.device else []
        overrides = [*args.overrides, f"data.max_frames={args.frames}", *device, *extra]
        cfg = load_config(args.config, overrides, args.preset)
        with tempfile.TemporaryDirectory() as tmp:
            metrics = run_slam(cfg, make_dataset(cfg.data), Path(tmp))
        results.append(
            {
                "variant": name,
                "overrides": overrides,
                "preset": args.preset,
                "frames": metrics["frames"],
                "timing": metrics["timing"],
                "memory": metrics["memory"],
                "ate_rmse_cm": metrics.get("ate", {}).get("rmse_cm"),
            }
        )
        print(json.dumps(results[-1], indent=1, default=float))
    info = {
        "cpu": cpu_model(),
        "cores": os.cpu_count(),
        "torch": torch.__version__,
        "torch_threads": torch.get_num_threads(),
        "device": cfg.device,
        "gpu": torch.cuda.get_device_name(cfg.device) if cfg.device.startswith("cuda") else None,
        "config": args.config,
    }
    Path(args.out).write_text(
        json.dumps({"machine": info, "runs": results}, indent=1, default=float)
    )
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
