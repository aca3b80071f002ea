#!/usr/bin/env python
"""ATE against a time shift of the estimate: is a sequence's error the tracker's or its timestamps'?

    python scripts/time_offset.py GROUNDTRUTH TRAJ [TRAJ ...] [--max 0.06] [--step 0.01]

GROUNDTRUTH: the dataset's full-rate ground truth in TUM format (TUM's groundtruth.txt); TRAJ: a
run folder (its traj_est.tum) or a TUM trajectory file, of neuv_slam or of the peer
(scripts/peer_open3d.py writes the same files). For each offset dt from -max to +max the ground
truth is taken at each frame's timestamp + dt and the ATE (rigid alignment) is printed
(neuv_slam.metrics.ate_time_offsets). Trackers that share nothing finding their best score at the
same dt mean the images' timestamps and the ground truth's disagree by dt: the ATE at 0 then has a
floor that no tracker can pass. This is a diagnostic; the protocol's ATE stays the one at 0.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from neuv_slam.metrics import ate_time_offsets, read_tum


def _trajectory_file(path: Path) -> Path:
    if path.is_dir():
        path = path / "traj_est.tum"
    if not path.is_file():
        raise ValueError(f"{path}: no such trajectory (a run folder or a TUM file)")
    return path


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("groundtruth", type=Path)
    p.add_argument("trajectories", type=Path, nargs="+")
    p.add_argument("--max", type=float, default=0.06, help="largest shift, seconds")
    p.add_argument("--step", type=float, default=0.01, help="seconds")
    args = p.parse_args(argv)
    if not (args.max >= 0 and args.step > 0):
        p.error("--max must be >= 0 and --step > 0")
    n = round(args.max / args.step)
    offsets = np.arange(-n, n + 1) * args.step
    try:
        gt_t, gt = read_tum(args.groundtruth)
        print("offset [ms]  " + " ".join(f"{dt * 1e3:7.0f}" for dt in offsets))
        for path in args.trajectories:
            est_t, est = read_tum(_trajectory_file(path))
            rows = ate_time_offsets(est_t, est, gt_t, gt, offsets)
            best = min(rows, key=lambda r: r["rmse_cm"])
            print(f"{path}\n  ATE [cm]   " + " ".join(f"{r['rmse_cm']:7.3f}" for r in rows))
            print(
                f"  best {best['offset_s'] * 1e3:+.0f} ms: {best['rmse_cm']:.3f} cm "
                f"({best['n_frames_used']} frames); at 0: {rows[n]['rmse_cm']:.3f} cm"
            )
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
