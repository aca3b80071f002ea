"""Time trilinear interpolation: the fused gather and blend (``field.interp.interpolate``) against
gathering the (N, 8, C) corner values and blending them with autograd (``interpolate_corners``).

Random vertex tables and points; C = 1 (the SDF) and C = 16 (the colour features); forward alone
(no_grad, as scoring and image rendering run) and forward + backward with the gradient to the
values (mapping), to the points (tracking) or both. Medians of ``--repeats`` round-robin timings:

    OMP_NUM_THREADS=1 python scripts/bench_interp.py [--points 20000] [--vertices 60000]
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

from neuv_slam.field.interp import interpolate, interpolate_corners


def _gathered(values: torch.Tensor, ids: torch.Tensor, uvw: torch.Tensor) -> torch.Tensor:
    corners = values.index_select(0, ids.reshape(-1)).reshape(*ids.shape, values.shape[1])
    return interpolate_corners(corners, uvw)


def _time(fn, values, ids, uvw, mode: str) -> float:
    t0 = time.perf_counter()
    if mode == "forward":
        with torch.no_grad():
            fn(values, ids, uvw)
    else:
        out = fn(values, ids, uvw)
        inputs = [x for x in (values, uvw) if x.requires_grad]
        torch.autograd.grad(out, inputs, torch.ones_like(out))
    return (time.perf_counter() - t0) * 1000


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--points", type=int, default=20000)
    parser.add_argument("--vertices", type=int, default=60000)
    parser.add_argument("--repeats", type=int, default=15)
    args = parser.parse_args()
    gen = torch.Generator().manual_seed(0)
    ids = torch.randint(0, args.vertices, (args.points, 8), generator=gen)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} thread(s), {args.points} points")
    print("| channels | pass | gathered ms | fused ms | ratio |\n|---|---|---:|---:|---:|")
    for c in (1, 16):
        for mode, grad_values, grad_uvw in (
            ("forward", False, False),
            ("forward + backward to values", True, False),
            ("forward + backward to points", False, True),
            ("forward + backward to both", True, True),
        ):
            values = torch.randn(args.vertices, c, generator=gen).requires_grad_(grad_values)
            uvw = torch.rand(args.points, 3, generator=gen).requires_grad_(grad_uvw)
            times: dict[str, list[float]] = {"gathered": [], "fused": []}
            for _ in range(args.repeats):
                for name, fn in (("gathered", _gathered), ("fused", interpolate)):
                    times[name].append(_time(fn, values, ids, uvw, mode))
            a, b = (statistics.median(times[k]) for k in ("gathered", "fused"))
            print(f"| {c} | {mode} | {a:.2f} | {b:.2f} | {a / b:.2f} |")


if __name__ == "__main__":
    main()
