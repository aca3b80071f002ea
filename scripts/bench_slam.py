"""Run a config for N frames and write its timing and memory figures as JSON.

    python scripts/bench_slam.py configs/tum/fr1_xyz.yaml --frames 144 --preset fast \
        --set data.root=../shared/data/tum_fr1_xyz_first150 --out bench_slam.json [--device cuda]

Several configurations can be compared in one process run (`--variant NAME:KEY=VALUE,KEY=VALUE`), so
their timings are measured under the same machine load; compare them as ratios.

`--sync` measures instead what the two-process mode's tracker gets per mapping step, against the
map's size: the map of `--frames` frames is tiled `--copies` times (copies 1 km apart, so the
frames see the same voxels and only the tables grow), then each of `--repeats` mapping steps is
followed by the delta the mapper sends (NeuralMap.delta + apply_delta, milliseconds and bytes)
and, for comparison, the whole-map snapshot sent before 2026-12-17 (a clone of the state and
load_state_dict):

    python scripts/bench_slam.py configs/tum/fr1_xyz.yaml --sync --frames 10 --copies 1 10 \
        --set data.root=../shared/data/tum_fr1_xyz_first150 --preset fast --out bench_sync.json
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import tempfile
import time
from pathlib import Path

import torch

from neuv_slam.config import load_config
from neuv_slam.datasets import make_dataset
from neuv_slam.metrics.timing import cpu_model
from neuv_slam.runs.runner import run_slam
from neuv_slam.runs.workers import clone_tensors
from neuv_slam.slam.system import SlamSystem

TILE_M = 1000.0  # metres between copies of the map (--sync)


def _tiled(cfg, base: SlamSystem, copies: int) -> SlamSystem:
    """A system whose map is `copies` copies of base's (the first where base's is), its keyframes."""
    system = SlamSystem(cfg, base.device)
    hmv, n = base.nmap.hmv, base.nmap.hmv.num_vertices
    rows = hmv.rows_since((0, 0, 0))
    step = round(TILE_M / hmv.voxel_size)  # sparse keys; dense keys and vertex coords: twice
    shift = {"sparse_keys": step, "dense_keys": 2 * step, "vertex_coords": 2 * step}
    for c in range(copies):
        copy = {k: v + c * shift[k] if k in shift else v + c * n for k, v in rows.items()}
        system.nmap.hmv.append(copy)
    field = system.nmap.field
    field.ensure_capacity(copies * n, system.mapper.optimizers[0])
    field_rows = base.nmap.field.rows(torch.arange(n))
    tiled = {k: v.repeat(copies, 1) for k, v in field_rows.items()}
    field.set_rows(torch.arange(copies * n), tiled)
    field.decoder.load_state_dict(base.nmap.field.decoder.state_dict())
    system.mapper.keyframes = list(base.mapper.keyframes)  # the windows of the steps timed
    return system


def sync_bench(args) -> None:
    cfg = load_config(
        args.config, [*args.overrides, f"data.max_frames={args.frames + 1}"], args.preset
    )
    ds = make_dataset(cfg.data)
    base = SlamSystem(cfg, cfg.device)
    for i in range(args.frames):
        base.process(ds[i])
    rows = []
    for copies in args.copies:
        mapper = _tiled(cfg, base, copies)
        tracker = SlamSystem(cfg, cfg.device)
        tracker.nmap.load_state_dict(mapper.nmap.state_dict())
        frame = mapper.to_device(ds[args.frames])
        pose = torch.as_tensor(ds[args.frames].c2w_gt, dtype=torch.float32)
        delta_ms, delta_bytes, full_ms = [], [], []
        for _ in range(args.repeats):
            since = mapper.nmap.hmv.counts()
            mapper.mapper.record_changes()
            mapper.map(frame, pose)
            t0 = time.perf_counter()
            delta = mapper.nmap.delta(since, mapper.mapper.changed_rows())
            tracker.nmap.apply_delta(delta)
            delta_ms.append((time.perf_counter() - t0) * 1000)
            delta_bytes.append(_nbytes(delta))
            t0 = time.perf_counter()
            snap = {k: v for k, v in mapper.nmap.state_dict().items()}
            other = SlamSystem(cfg, cfg.device)
            other.nmap.load_state_dict(clone_tensors(snap))
            full_ms.append((time.perf_counter() - t0) * 1000)
        rows.append(
            {
                "copies": copies,
                "vertices": mapper.nmap.hmv.num_vertices,
                "delta_ms_median": statistics.median(delta_ms),
                "delta_mb_median": statistics.median(delta_bytes) / 2**20,
                "snapshot_ms_median": statistics.median(full_ms),
            }
        )
        print(json.dumps(rows[-1]))
    lo, hi = rows[0], rows[-1]
    summary = {
        "delta_ms_ratio": hi["delta_ms_median"] / lo["delta_ms_median"],
        "snapshot_ms_ratio": hi["snapshot_ms_median"] / lo["snapshot_ms_median"],
    }
    print(json.dumps(summary))
    info = {"cpu": cpu_model(), "torch_threads": torch.get_num_threads(), "device": cfg.device}
    Path(args.out).write_text(json.dumps({"machine": info, "sync": rows, **summary}, indent=1))
    print(f"wrote {args.out}")


def _nbytes(x) -> int:
    if isinstance(x, torch.Tensor):
        return x.numel() * x.element_size()
    if isinstance(x, dict):
        return sum(_nbytes(v) for v in x.values())
    return 0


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
    parser.add_argument("--sync", action="store_true", help="the map-sharing benchmark (above)")
    parser.add_argument("--copies", type=int, nargs="+", default=[1, 10], help="--sync: map sizes")
    parser.add_argument("--repeats", type=int, default=5, help="--sync: mapping steps per size")
    args = parser.parse_args()
    if args.threads > 0:
        torch.set_num_threads(args.threads)
    if args.sync:
        sync_bench(args)
        return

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
