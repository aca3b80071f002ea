"""Time tracking and mapping iterations of this source tree on one frame, for alternated comparisons.

    OMP_NUM_THREADS=1 python TREE/scripts/bench_iter.py configs/tum/fr1_xyz.yaml [--preset fast] \
        --set data.root=/abs/path/tum_fr1_xyz_first150 [--frames 5] [--tracks 8] [--maps 4]

The system processes `--frames` frames as a run would, then tracks the next frame `--tracks` times
and maps it `--maps` times (the same map and frame each time, so every call does the same work).
Printed: the fastest call's milliseconds per iteration and per call, for tracking and for mapping.
The script imports neuv_slam from the tree it sits in: run it from two trees in turn (old, new,
old, new, ...) so that a drift of the machine's speed falls on both, and compare per round.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from neuv_slam.config import load_config
from neuv_slam.datasets import make_dataset
from neuv_slam.run import add_config_options
from neuv_slam.slam.system import SlamSystem


def time_iterations(cfg, frames: int, tracks: int, maps: int) -> dict[str, float]:
    """Fastest call of `tracks` trackings and `maps` mappings of frame `frames` after processing
    frames 0 .. frames - 1: milliseconds per call and per iteration (means over the call's
    iterations, as metrics.json's timing)."""
    ds = make_dataset(cfg.data)
    if len(ds) <= frames:
        raise SystemExit(f"bench_iter: --frames {frames} needs at least {frames + 1} frames")
    system = SlamSystem(cfg, cfg.device)
    for i in range(frames):
        system.process(ds[i])
    fd = system.to_device(ds[frames])
    track_call, track_iter, map_call, map_iter = [], [], [], []
    res = None
    for _ in range(tracks):
        t0 = time.perf_counter()
        res = system.track(fd)
        track_call.append((time.perf_counter() - t0) * 1000)
        if not res.iter_ms:
            raise SystemExit(f"bench_iter: frame {frames} was not tracked ({res.skipped})")
        track_iter.append(statistics.mean(res.iter_ms))
    for _ in range(maps):
        n = len(system.mapper.iter_ms)
        t0 = time.perf_counter()
        system.map(fd, res.c2w)
        map_call.append((time.perf_counter() - t0) * 1000)
        if len(system.mapper.iter_ms) == n:
            raise SystemExit(f"bench_iter: frame {frames} was not mapped (the log says why)")
        map_iter.append(statistics.mean(system.mapper.iter_ms[n:]))
    return {
        "track_call_ms": min(track_call),
        "track_iter_ms": min(track_iter),
        "map_call_ms": min(map_call),
        "map_iter_ms": min(map_iter),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("config")
    add_config_options(parser)
    parser.add_argument("--frames", type=int, default=5, help="frames processed first")
    parser.add_argument("--tracks", type=int, default=8, help="trackings of the next frame")
    parser.add_argument("--maps", type=int, default=4, help="mappings of the next frame")
    args = parser.parse_args()
    if min(args.frames, args.tracks, args.maps) < 1:
        raise SystemExit("bench_iter: --frames, --tracks and --maps must be >= 1")
    cfg = load_config(
        args.config, [*args.overrides, f"data.max_frames={args.frames + 1}"], args.preset
    )
    t = time_iterations(cfg, args.frames, args.tracks, args.maps)
    print(
        f"{Path(__file__).resolve().parents[1]}: tracking {t['track_iter_ms']:.2f} ms per "
        f"iteration ({t['track_call_ms']:.1f} per call), mapping {t['map_iter_ms']:.2f} ms per "
        f"iteration ({t['map_call_ms']:.1f} per call); fastest of {args.tracks} / {args.maps}"
    )


if __name__ == "__main__":
    main()
