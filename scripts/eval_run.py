#!/usr/bin/env python
"""Evaluate one run folder: trajectory, reconstruction and rendering metrics into its metrics.json.

    python scripts/eval_run.py RUN_DIR [--gt-mesh PATH] [--every 5] [--no-keyframes]
                               [--mask-invalid-depth] [--cull frustum_depth] [--no-cull-gt] ...

ATE / RPE, reconstruction (Acc, Comp, Ratio) and rendering (PSNR, SSIM, MS-SSIM, LPIPS, depth L1)
metrics are merged into RUN_DIR/metrics.json; what each is and how it is paired, culled and
rendered: neuv_slam/runs/evaluate.py, which holds the evaluation (this script is its command line).
"""

from __future__ import annotations

import sys
from collections.abc import Sequence

from neuv_slam.runs.evaluate import EvalOptions, build_parser, evaluate

__all__ = ["EvalOptions", "build_parser", "evaluate", "main"]


def main(argv: Sequence[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    args = build_parser().parse_args(argv)
    try:
        out = evaluate(args.run_dir, EvalOptions.from_args(args), argv=argv)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    ate_ = out["ate"]
    print(
        f"{args.run_dir}: ATE RMSE {ate_.get('rmse_cm', float('nan')):.3f} cm"
        if "rmse_cm" in ate_
        else f"{args.run_dir}: ATE {ate_['reason']}"
    )
    if "reconstruction" in out and "unavailable" in out["reconstruction"]:
        print(f"  reconstruction: {out['reconstruction']['unavailable']}")
    elif "reconstruction" in out:
        r = out["reconstruction"]
        print(
            f"  Acc {r['acc_cm']:.2f} cm  Comp {r['comp_cm']:.2f} cm  "
            f"Ratio {r['comp_ratio_pct']:.1f} %"
        )
    r = out.get("rendering", {})
    if r.get("psnr") is not None:
        print(f"  PSNR {r['psnr']:.2f} dB  SSIM {r['ssim']:.3f}  LPIPS {r['lpips_status']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
