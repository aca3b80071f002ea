#!/usr/bin/env python
"""Evaluate one run folder: trajectory, reconstruction and rendering metrics into its metrics.json.

    python scripts/eval_run.py RUN_DIR [--gt-mesh PATH] [--every 5] [--no-keyframes]
                               [--mask-invalid-depth] [--cull frustum_depth] [--no-cull-gt] ...

- ATE and RPE (neuv_slam.eval.trajectory) of `traj_est.txt` (the poses; `traj_est.tum` gives their
  timestamps) against `traj_gt.tum`, paired by timestamp; without traj_gt.tum, against the dataset's
  ground truth (the dataset rebuilt from the run's config.yaml, paired by frame and checked by
  timestamp).
- Reconstruction (neuv_slam.eval.reconstruction) of `mesh.ply` against the GT mesh (`--gt-mesh`,
  else the config's eval.gt_mesh, else the dataset's own mesh, as the built-in synthetic scene has),
  both culled to what the cameras observed (`--cull`; `--no-cull-gt` for GT meshes that are culled
  already, as Replica's cull_replica_mesh, which matches NICE-SLAM's protocol with `--cull frustum`).
- Rendering: the run's map (neuv_slam.slam.checkpoint.load_run) rendered at the *estimated* pose of
  every k-th processed frame, compared with the input frame: PSNR, SSIM, MS-SSIM, LPIPS (or
  "unavailable" and why), depth L1; comparison pictures in `plots/eval_render_%06d.png`.

Results are merged into metrics.json under the keys `ate`, `rpe`, `reconstruction`, `rendering`
and `eval` (which ends with `"complete": true`); every other key is left as it was. Relative paths
in the run's config (data.root, eval.gt_mesh) are relative to the current directory, as in the run.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch

from neuv_slam.config import Config, load_config
from neuv_slam.datasets import RGBDDataset, make_dataset
from neuv_slam.eval.image_metrics import MS_SSIM_WEIGHTS, ms_ssim, psnr, ssim
from neuv_slam.eval.trajectory import ate, read_matrices, read_tum, rpe
from neuv_slam.slam.outputs import merge_metrics

MS_SSIM_WINDOW = 11
TIMESTAMP_TOL = 1e-4  # seconds; trajectories are written with 6 decimals


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("run_dir", type=Path, metavar="RUN_DIR")
    p.add_argument(
        "--gt-mesh", help="GT mesh (PLY); default: eval.gt_mesh, else the dataset's mesh"
    )
    p.add_argument("--every", type=int, help="render every k-th frame (default: eval.render_every)")
    p.add_argument("--no-keyframes", action="store_true", help="leave keyframes out of rendering")
    p.add_argument(
        "--mask-invalid-depth",
        action="store_true",
        help="PSNR/SSIM/MS-SSIM/LPIPS only over pixels with valid input depth",
    )
    p.add_argument("--images", type=int, default=8, help="comparison pictures saved (-1 = all)")
    p.add_argument("--align", choices=["rigid", "none"], default="rigid", help="ATE alignment")
    p.add_argument(
        "--cull",
        choices=["frustum_depth", "frustum", "none"],
        default="frustum_depth",
        help="mesh culling to the observed part (frustum_depth: frusta + depth test, frustum: "
        "NICE-SLAM's frusta only)",
    )
    p.add_argument("--no-cull-gt", action="store_true", help="the GT mesh is culled already")
    p.add_argument("--cull-stride", type=int, default=1, help="use every n-th camera for culling")
    p.add_argument(
        "--cull-max-edge",
        type=float,
        default=0.05,
        help="subdivide faces to edges <= this (metres) before culling (0 = off)",
    )
    p.add_argument("--icp", action="store_true", help="ICP-align the reconstruction to the GT mesh")
    p.add_argument("--recon-points", type=int, default=200_000, help="points sampled per mesh")
    p.add_argument("--no-render", action="store_true", help="skip the rendering metrics")
    p.add_argument("--device", default="cpu", help="device the map is loaded on for rendering")
    return p


# ---------------------------------------------------------------------------------------------------
# Inputs.


class _Lazy:
    """The run's config and dataset, built on first use (evaluating from traj_gt.tum without
    rendering or depth culling never opens the dataset, whose files may not be on this machine)."""

    def __init__(self, run_dir: Path):
        self.run_dir = run_dir
        self._cfg: Config | None = None
        self._dataset: RGBDDataset | None = None

    @property
    def cfg(self) -> Config:
        if self._cfg is None:
            self._cfg = load_config(self.run_dir / "config.yaml")
        return self._cfg

    @property
    def dataset(self) -> RGBDDataset:
        if self._dataset is None:
            self._dataset = make_dataset(self.cfg.data)
        return self._dataset


def _estimate(run_dir: Path) -> tuple[np.ndarray, np.ndarray]:
    """(timestamps (N,), c2w (N, 4, 4)) of the processed frames."""
    for name in ("traj_est.txt", "traj_est.tum"):
        if not (run_dir / name).is_file():
            raise ValueError(f"{run_dir}: {name} is missing (not a finished run folder?)")
    poses = read_matrices(run_dir / "traj_est.txt")
    stamps, _ = read_tum(run_dir / "traj_est.tum")
    if len(stamps) != len(poses):
        raise ValueError(
            f"{run_dir}: traj_est.tum has {len(stamps)} lines but traj_est.txt has {len(poses)}"
        )
    return stamps, poses


def _pair(ref: np.ndarray, query: np.ndarray) -> np.ndarray:
    """Index into ref (N,) of each query (M,) timestamp, -1 where none lies within TIMESTAMP_TOL."""
    order = np.argsort(ref, kind="stable")
    s = ref[order]
    j = np.searchsorted(s, query)
    lo, hi = np.clip(j - 1, 0, len(s) - 1), np.clip(j, 0, len(s) - 1)
    best = np.where(np.abs(s[lo] - query) <= np.abs(s[hi] - query), lo, hi)
    return np.where(np.abs(s[best] - query) < TIMESTAMP_TOL, order[best], -1)


def dataset_frames(run_dir: Path, stamps: np.ndarray, ds: RGBDDataset) -> np.ndarray:
    """(N,) dataset index of each estimated pose, matched by timestamp (ValueError if none)."""
    idx = _pair(ds.timestamps, stamps)
    missing = np.flatnonzero(idx < 0)
    if missing.size:
        n = int(missing[0])
        raise ValueError(
            f"{run_dir / 'traj_est.tum'}: pose {n} has timestamp {stamps[n]:.6f}, which no frame "
            f"of the dataset of config.yaml ({ds.name} {ds.sequence}) has: not the sequence this "
            "run processed"
        )
    return idx


def _ground_truth(run_dir: Path, stamps: np.ndarray, lazy: _Lazy) -> tuple[np.ndarray | None, str]:
    """(N, 4, 4) GT paired with the estimate (NaN where a frame has none) and where it came from."""
    gt = np.full((len(stamps), 4, 4), np.nan)
    gt_path = run_dir / "traj_gt.tum"
    if gt_path.is_file():
        gt_stamps, gt_poses = read_tum(gt_path)
        j = _pair(gt_stamps, stamps)
        gt[j >= 0] = gt_poses[j[j >= 0]]
        return gt, f"{gt_path.name}, paired by timestamp"
    ds = lazy.dataset
    if not ds.has_gt:
        return None, f"no {gt_path.name} and dataset {ds.name} has no ground truth"
    for n, i in enumerate(dataset_frames(run_dir, stamps, ds)):
        pose = ds.gt_pose(int(i))
        if pose is not None:
            gt[n] = pose
    return gt, f"dataset {ds.name} {ds.sequence} ground truth, paired by timestamp"


# ---------------------------------------------------------------------------------------------------
# Metrics.


def eval_trajectory(
    run_dir: Path, lazy: _Lazy, align: str, stamps: np.ndarray, est: np.ndarray
) -> tuple[dict, dict | None, np.ndarray | None]:
    """ate and rpe blocks and the GT paired with est (None if there is none)."""
    gt, source = _ground_truth(run_dir, stamps, lazy)
    if gt is None:
        return {"available": False, "reason": source}, None, None
    out = ate(est, gt, align=align)
    out["gt_source"] = source
    rel = rpe(est, gt, delta=1) if len(est) > 1 else None
    return out, rel, gt


class _Depths(Sequence):
    """Depth maps of the given dataset frames, read one at a time (all of them would not fit)."""

    def __init__(self, dataset: RGBDDataset, frames: np.ndarray):
        self.dataset, self.frames = dataset, frames

    def __len__(self) -> int:
        return len(self.frames)

    def __getitem__(self, n):
        return self.dataset[int(self.frames[n])].depth


def eval_reconstruction(
    run_dir: Path,
    lazy: _Lazy,
    args: argparse.Namespace,
    stamps: np.ndarray,
    est: np.ndarray,
    gt: np.ndarray | None,
) -> dict | None:
    import trimesh

    from neuv_slam.eval.reconstruction import cull_mesh, reconstruction_metrics

    gt_mesh_path = args.gt_mesh or lazy.cfg.eval.gt_mesh
    if not gt_mesh_path:
        if lazy.cfg.data.dataset != "synthetic":  # the one dataset that ships its GT mesh
            return None
        gt_mesh_path = lazy.dataset.mesh_path
    if not args.gt_mesh and not Path(gt_mesh_path).is_file():
        # The config's default GT mesh location (e.g. Replica's culled meshes) is not there: the run
        # is still evaluated, without reconstruction metrics, and says why.
        return {"unavailable": f"GT mesh not found: {gt_mesh_path} (give --gt-mesh)"}
    for path in (run_dir / "mesh.ply", Path(gt_mesh_path)):
        if not path.is_file():
            raise ValueError(f"reconstruction: mesh not found: {path}")
    rec = trimesh.load(run_dir / "mesh.ply", force="mesh")
    gt_mesh = trimesh.load(gt_mesh_path, force="mesh")
    # Culling uses the GT cameras where they exist (NICE-SLAM), else the estimate.
    poses = gt if gt is not None and np.isfinite(gt).all(axis=(1, 2)).any() else est
    info: dict[str, Any] = {"gt_mesh": str(gt_mesh_path), "cull": args.cull}
    if args.cull != "none":
        depths = None
        if args.cull == "frustum_depth":
            depths = _Depths(lazy.dataset, dataset_frames(run_dir, stamps, lazy.dataset))
        kw = {"depths": depths, "mode": args.cull, "stride": args.cull_stride}
        intr = lazy.dataset.intrinsics
        rec, info["cull_rec"] = cull_mesh(_fine(rec, args.cull_max_edge), poses, intr, **kw)
        if not args.no_cull_gt:
            gt_mesh = _fine(gt_mesh, args.cull_max_edge)
            gt_mesh, info["cull_gt"] = cull_mesh(gt_mesh, poses, intr, **kw)
        info["cull_poses"] = "ground truth" if poses is gt else "estimated"
        info["cull_max_edge"] = args.cull_max_edge
    out = reconstruction_metrics(
        rec, gt_mesh, n_points=args.recon_points, align="icp" if args.icp else "none"
    )
    culled = (
        "no culling"
        if args.cull == "none"
        else f"reconstruction{'' if args.no_cull_gt else ' and GT'} culled ({args.cull}, "
        f"{info['cull_poses']} poses, faces first subdivided to edges <= "
        f"{args.cull_max_edge * 100:g} cm)"
        + ("; GT mesh culled beforehand" if args.no_cull_gt else "")
    )
    out["protocol"] = f"{culled}; {out['protocol']}"
    return {**out, **info}


def _fine(mesh, max_edge: float):
    """The mesh with every edge <= max_edge metres (0 = as is).

    Culling keeps a face only if all three vertices were seen, so a large face (a wall as two
    triangles, as the synthetic scene's GT mesh has) that is only partly seen would be lost whole.
    """
    import trimesh

    if max_edge <= 0 or mesh.edges_unique_length.max() <= max_edge:
        return mesh
    v, f = trimesh.remesh.subdivide_to_size(mesh.vertices, mesh.faces, max_edge, max_iter=16)
    return trimesh.Trimesh(v, f, process=False)


class _Lpips:
    """LPIPS per frame, or None with `status` saying why it is unavailable (never a made-up value)."""

    def __init__(self) -> None:
        self.status = "ok"
        try:
            from neuv_slam.eval.lpips import LPIPSUnavailable, lpips
        except ImportError as e:
            self.status = f"unavailable: neuv_slam.eval.lpips cannot be imported ({e})"
            return
        self._fn, self._unavailable = lpips, LPIPSUnavailable

    def __call__(self, pred: torch.Tensor, gt: torch.Tensor) -> float | None:
        if self.status != "ok":
            return None
        try:
            return float(self._fn(pred, gt))
        except self._unavailable as e:
            self.status = f"unavailable: {e}"
            return None


def _as_image(x: Any, name: str, shape: tuple[int, ...]) -> torch.Tensor:
    t = torch.as_tensor(x).detach().to("cpu", torch.float32)
    if tuple(t.shape) != shape:
        raise ValueError(f"render: {name} has shape {tuple(t.shape)}, expected {shape}")
    if not torch.isfinite(t).all():
        raise ValueError(f"render: {name} has non-finite values")
    return t


def _colour_depth(depth: np.ndarray, d_max: float) -> np.ndarray:
    d8 = np.clip(depth / max(d_max, 1e-6) * 255, 0, 255).astype(np.uint8)
    out = cv2.applyColorMap(d8, cv2.COLORMAP_TURBO)
    out[depth <= 0] = 0
    return out


def save_comparison(path: Path, frame, rgb: np.ndarray, depth: np.ndarray, text: str) -> None:
    """2x2 picture: input / rendered colour on top, input / rendered depth (same scale) below."""
    valid = frame.depth[frame.depth > 0]
    d_max = float(np.percentile(valid, 99)) if valid.size else float(depth.max(initial=1.0))
    top = np.concatenate([frame.rgb, np.clip(rgb, 0, 1)], axis=1)
    top = cv2.cvtColor((top * 255 + 0.5).astype(np.uint8), cv2.COLOR_RGB2BGR)
    bottom = np.concatenate([_colour_depth(frame.depth, d_max), _colour_depth(depth, d_max)], 1)
    img = np.concatenate([top, bottom], axis=0)
    scale = max(img.shape[1] / 1200, 0.4)
    for (x, y), label in [
        ((0, 0), "input"),
        ((frame.rgb.shape[1], 0), f"rendered  {text}"),
        ((0, frame.rgb.shape[0]), f"input depth (0-{d_max:.1f} m)"),
        ((frame.rgb.shape[1], frame.rgb.shape[0]), "rendered depth"),
    ]:
        org = (x + 5, y + int(22 * scale))
        cv2.putText(img, label, org, cv2.FONT_HERSHEY_SIMPLEX, 0.6 * scale, (255, 255, 255), 2)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), img):
        raise OSError(f"cannot write {path}")


def eval_rendering(
    run_dir: Path,
    lazy: _Lazy,
    args: argparse.Namespace,
    stamps: np.ndarray,
    est: np.ndarray,
    load_state: Callable,
) -> dict:
    every = args.every if args.every is not None else lazy.cfg.eval.render_every
    if every < 1:
        raise ValueError(f"--every must be >= 1, got {every}")
    ds = lazy.dataset
    index = dataset_frames(run_dir, stamps, ds)
    state = load_state(run_dir, args.device)
    keyframes = {int(k) for k in state.keyframe_indices}
    # (pose line, dataset frame): every k-th processed frame, keyframes (dataset indices) optional.
    lines = [
        (n, int(index[n]))
        for n in range(0, len(est), every)
        if not (args.no_keyframes and int(index[n]) in keyframes)
    ]
    if not lines:
        raise ValueError(f"{run_dir}: no frame left to render (every {every}, keyframes excluded)")
    frames = [i for _, i in lines]
    lpips_fn = _Lpips()
    k = ds.intrinsics
    big_enough = min(k.height, k.width) >= MS_SSIM_WINDOW * 2 ** (len(MS_SSIM_WEIGHTS) - 1)
    n_img = len(frames) if args.images < 0 else args.images
    picks = (
        set(np.linspace(0, len(frames) - 1, n_img).round().astype(int).tolist()) if n_img else set()
    )
    per_frame = []
    for n, (line, i) in enumerate(lines):
        frame = ds[i]
        with torch.no_grad():
            rgb, depth = state.render(torch.as_tensor(est[line], dtype=torch.float32), k)
        rgb = _as_image(rgb, "rgb", (k.height, k.width, 3)).clamp(0, 1)
        depth = _as_image(depth, "depth", (k.height, k.width))
        gt_rgb = torch.from_numpy(frame.rgb)
        gt_depth = torch.from_numpy(frame.depth)
        valid = gt_depth > 0
        mask = valid if args.mask_invalid_depth else None
        row = {
            "frame": i,
            "psnr": float(psnr(rgb, gt_rgb, mask=mask)),
            "ssim": float(ssim(rgb, gt_rgb, mask=mask)),
            "ms_ssim": float(ms_ssim(rgb, gt_rgb, mask=mask)) if big_enough else None,
            "depth_l1_cm": float((depth - gt_depth).abs()[valid].mean() * 100)
            if valid.any()
            else None,
        }
        pair = (rgb, gt_rgb) if mask is None else (rgb * mask[..., None], gt_rgb * mask[..., None])
        row["lpips"] = lpips_fn(*pair)
        per_frame.append(row)
        if n in picks:
            text = f"frame {i}  PSNR {row['psnr']:.2f} dB"
            save_comparison(
                run_dir / "plots" / f"eval_render_{i:06d}.png",
                frame,
                rgb.numpy(),
                depth.numpy(),
                text,
            )

    def mean(key: str) -> float | None:
        vals = [r[key] for r in per_frame if r[key] is not None]
        return float(np.mean(vals)) if vals else None

    ms_status = "ok" if big_enough else f"unavailable: images of {k.width}x{k.height} are too small"
    masking = (
        "pixels with invalid input depth excluded (LPIPS: both images zeroed there)"
        if args.mask_invalid_depth
        else "all pixels"
    )
    protocol = (
        f"map rendered at the estimated pose of every k-th processed frame (k = {every}) "
        f"(keyframes {'excluded' if args.no_keyframes else 'included'}), compared with the input "
        f"frame at {k.width}x{k.height}, rendered colour clamped to [0, 1]; {masking}; "
        "mean over frames of per-frame PSNR, SSIM "
        "(11x11 Gaussian, sigma 1.5), MS-SSIM (5 scales), LPIPS (AlexNet); depth L1 (cm) over "
        "pixels with valid input depth"
    )
    return {
        "psnr": mean("psnr"),
        "ssim": mean("ssim"),
        "ms_ssim": mean("ms_ssim"),
        "lpips": mean("lpips"),
        "depth_l1_cm": mean("depth_l1_cm"),
        "ms_ssim_status": ms_status,
        "lpips_status": lpips_fn.status,
        "every": every,
        "keyframes": "excluded" if args.no_keyframes else "included",
        "mask_invalid_depth": bool(args.mask_invalid_depth),
        "frames": frames,
        "n_frames": len(frames),
        "per_frame": per_frame,
        "protocol": protocol,
    }


# ---------------------------------------------------------------------------------------------------
# Driver.


def _default_load_state(run_dir: Path, device: str):
    from neuv_slam.slam.checkpoint import load_run

    return load_run(run_dir, device=device)


def evaluate(
    run_dir: Path, args: argparse.Namespace, load_state: Callable = _default_load_state
) -> dict:
    """Compute every metric of the run and merge them into RUN_DIR/metrics.json; returns them."""
    if not (run_dir / "config.yaml").is_file():
        raise ValueError(f"{run_dir}: not a run folder (no config.yaml)")
    lazy = _Lazy(run_dir)
    start = time.perf_counter()
    out: dict[str, Any] = {}
    stamps, est = _estimate(run_dir)
    out["ate"], rel, gt = eval_trajectory(run_dir, lazy, args.align, stamps, est)
    if rel is not None:
        out["rpe"] = rel
    recon = eval_reconstruction(run_dir, lazy, args, stamps, est, gt)
    if recon is not None:
        out["reconstruction"] = recon
    if not args.no_render:
        if not (run_dir / "checkpoint.pt").is_file():
            out["rendering"] = {"available": False, "reason": "no checkpoint.pt in the run folder"}
        else:
            out["rendering"] = eval_rendering(run_dir, lazy, args, stamps, est, load_state)
    out["eval"] = {
        "command": " ".join(["scripts/eval_run.py", *sys.argv[1:]]),
        "finished": time.strftime("%Y-%m-%dT%H:%M:%S"),
        "seconds": time.perf_counter() - start,
        "complete": True,
    }
    merge_metrics(run_dir, out)
    return out


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        out = evaluate(args.run_dir, args)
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
