#!/usr/bin/env python
"""The convergence figure: PSNR of one fixed view against wall-clock time, for one or more runs.

    python scripts/plot_convergence.py RUN_DIR [RUN_DIR ...] [--label NAME ...] [--out PNG]

Reads RUN_DIR/convergence.json, which the pipeline writes when `eval.convergence_every_s > 0`: a
list of {"wall_s": seconds of run time (evaluation renders excluded, continued across --resume),
"psnr": dB of the fixed view, "frame": the dataset index of that view}.
Several runs are drawn on one figure (e.g. the SDF-activation variants), as the paper compares
methods. Drawn with OpenCV, so no plotting library is needed. Default output:
RUN_DIR/plots/convergence.png of the first run.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import cv2
import numpy as np

W, H = 800, 500
LEFT, RIGHT, TOP, BOTTOM = 70, 20, 40, 55
# Matplotlib's tab10, as BGR.
PALETTE = [(180, 119, 31), (14, 127, 255), (44, 160, 44), (40, 39, 214), (189, 103, 148)]
FONT = cv2.FONT_HERSHEY_SIMPLEX


def read_convergence(path: Path) -> np.ndarray:
    """(K, 3) float64 rows (wall_s, psnr, frame) sorted by time; ValueError naming file, entry."""
    if not path.is_file():
        raise ValueError(f"{path} not found (run with eval.convergence_every_s > 0)")
    try:
        data = json.loads(path.read_text())
    except ValueError as e:
        raise ValueError(f"{path}: invalid JSON: {e}") from e
    if not isinstance(data, list) or not data:
        raise ValueError(f"{path}: expected a non-empty list of {{wall_s, psnr, frame}} entries")
    rows = []
    for i, entry in enumerate(data):
        try:
            row = [float(entry["wall_s"]), float(entry["psnr"]), float(entry["frame"])]
        except (KeyError, TypeError, ValueError):
            raise ValueError(
                f"{path}: entry {i} is not {{wall_s, psnr, frame}}: {entry!r}"
            ) from None
        if not all(math.isfinite(v) for v in row) or row[0] < 0:
            raise ValueError(f"{path}: entry {i} has a non-finite or negative value: {entry!r}")
        rows.append(row)
    out = np.array(rows)
    return out[np.argsort(out[:, 0], kind="stable")]


def nice_ticks(lo: float, hi: float, n: int = 6) -> np.ndarray:
    """Round tick values (1, 2 or 5 x 10^k apart) covering [lo, hi]."""
    raw = max(hi - lo, 1e-9) / n
    mag = 10 ** math.floor(math.log10(raw))
    step = next(s * mag for s in (1, 2, 5, 10) if s * mag >= raw)
    return np.arange(math.floor(lo / step), math.ceil(hi / step) + 1) * step


def plot(series: list[tuple[str, np.ndarray]], path: Path) -> None:
    """Draw the PSNR curves (label, (K, 3) rows) into a W x H PNG at path."""
    t_max = max(float(s[:, 0].max()) for _, s in series)
    p_all = np.concatenate([s[:, 1] for _, s in series])
    xt = nice_ticks(0.0, t_max)
    yt = nice_ticks(float(p_all.min()), float(p_all.max()))
    x0, x1, y0, y1 = xt[0], xt[-1], yt[0], yt[-1]

    def px(t: np.ndarray, p: np.ndarray) -> np.ndarray:
        u = LEFT + (t - x0) / (x1 - x0) * (W - LEFT - RIGHT)
        v = H - BOTTOM - (p - y0) / (y1 - y0) * (H - TOP - BOTTOM)
        return np.stack([u, v], -1).round().astype(np.int32)

    img = np.full((H, W, 3), 255, np.uint8)
    for t in xt:
        ((u, _),) = px(np.array([t]), np.array([y0]))
        cv2.line(img, (u, TOP), (u, H - BOTTOM), (225, 225, 225), 1)
        cv2.putText(img, f"{t:g}", (u - 10, H - BOTTOM + 20), FONT, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    for p in yt:
        ((_, v),) = px(np.array([x0]), np.array([p]))
        cv2.line(img, (LEFT, v), (W - RIGHT, v), (225, 225, 225), 1)
        cv2.putText(img, f"{p:g}", (LEFT - 45, v + 5), FONT, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.rectangle(img, (LEFT, TOP), (W - RIGHT, H - BOTTOM), (0, 0, 0), 1)
    cv2.putText(
        img, "wall-clock time [s]", (W // 2 - 70, H - 12), FONT, 0.5, (0, 0, 0), 1, cv2.LINE_AA
    )
    cv2.putText(
        img, "PSNR [dB] of a fixed view", (LEFT, TOP - 14), FONT, 0.5, (0, 0, 0), 1, cv2.LINE_AA
    )
    for k, (label, s) in enumerate(series):
        colour = PALETTE[k % len(PALETTE)]
        pts = px(s[:, 0], s[:, 1])
        cv2.polylines(img, [pts], False, colour, 2, cv2.LINE_AA)
        for u, v in pts:
            cv2.circle(img, (int(u), int(v)), 3, colour, -1, cv2.LINE_AA)
        y = H - BOTTOM - 15 - 20 * (len(series) - 1 - k)
        cv2.line(img, (W - RIGHT - 200, y - 4), (W - RIGHT - 175, y - 4), colour, 2)
        cv2.putText(img, label[:28], (W - RIGHT - 168, y), FONT, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), img):
        raise OSError(f"cannot write {path}")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("run_dirs", nargs="+", type=Path, metavar="RUN_DIR")
    parser.add_argument("--label", action="append", help="legend label per run (default: folder)")
    parser.add_argument("--out", type=Path, help="PNG path (default RUN_DIR/plots/convergence.png)")
    args = parser.parse_args(argv)
    labels = args.label or [d.name for d in args.run_dirs]
    if len(labels) != len(args.run_dirs):
        print(f"error: {len(labels)} labels for {len(args.run_dirs)} runs", file=sys.stderr)
        return 2
    try:
        series = [
            (lb, read_convergence(d / "convergence.json"))
            for lb, d in zip(labels, args.run_dirs, strict=True)
        ]
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    out = args.out or args.run_dirs[0] / "plots" / "convergence.png"
    plot(series, out)
    for label, s in series:
        print(
            f"{label}: {len(s)} points, PSNR {s[0, 1]:.2f} dB at {s[0, 0]:.1f} s -> "
            f"{s[-1, 1]:.2f} dB at {s[-1, 0]:.1f} s"
        )
    print(f"-> {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
