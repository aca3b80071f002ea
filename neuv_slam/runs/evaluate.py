"""Evaluate one run folder: trajectory, reconstruction and rendering metrics into its metrics.json.

The library behind scripts/eval_run.py (its CLI is `build_parser`'s options):

- ATE and RPE (neuv_slam.metrics.trajectory) of `traj_est.txt` (the poses; `traj_est.tum` gives their
  timestamps) against `traj_gt.tum`, paired by timestamp; without traj_gt.tum, against the dataset's
  ground truth (the dataset rebuilt from the run's config.yaml, paired by frame and checked by
  timestamp; neuv_slam.runs.inputs).
- Reconstruction (neuv_slam.metrics.reconstruction) of `mesh.ply` against the GT mesh (`--gt-mesh`,
  else the config's eval.gt_mesh, else the dataset's own mesh, as the built-in synthetic scene has),
  both culled to what the cameras observed (`--cull`; `--no-cull-gt` for GT meshes that are culled
  already, as Replica's cull_replica_mesh, which matches NICE-SLAM's protocol with `--cull frustum`).
- Rendering (neuv_slam.runs.render_eval): the run's map (neuv_slam.runs.folder.load_run) rendered
  at the *estimated* pose of every k-th processed frame, compared with the input frame: PSNR, SSIM,
  MS-SSIM, LPIPS (or "unavailable" and why), depth L1; comparison pictures in
  `plots/eval_render_%06d.png`.

Results are merged into metrics.json under the keys `ate`, `rpe`, `reconstruction`, `rendering`
and `eval` (which ends with `"complete": true`); every other key is left as it was. Relative paths
in the run's config (data.root, eval.gt_mesh) are relative to the current directory, as in the run.
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from neuv_slam.datasets import RGBDDataset
from neuv_slam.metrics.trajectory import ate, rpe
from neuv_slam.runs.folder import CHECKPOINT, CONFIG, MESH, merge_metrics
from neuv_slam.runs.inputs import (
    EvalOptions,
    RunInputs,
    dataset_frames,
    ground_truth,
    read_estimate,
)
from neuv_slam.runs.render_eval import eval_rendering

__all__ = ["EvalOptions", "build_parser", "eval_reconstruction", "eval_trajectory", "evaluate"]


_D = EvalOptions()  # the parser's defaults are the options' own


def build_parser() -> argparse.ArgumentParser:
    """The options of scripts/eval_run.py (RUN_DIR, then EvalOptions' fields)."""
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
    p.add_argument(
        "--images", type=int, default=_D.images, help="comparison pictures saved (-1 = all)"
    )
    p.add_argument("--align", choices=["rigid", "none"], default=_D.align, help="ATE alignment")
    p.add_argument(
        "--cull",
        choices=["frustum_depth", "frustum", "none"],
        default=_D.cull,
        help="mesh culling to the observed part (frustum_depth: frusta + depth test, frustum: "
        "NICE-SLAM's frusta only)",
    )
    p.add_argument("--no-cull-gt", action="store_true", help="the GT mesh is culled already")
    p.add_argument(
        "--cull-stride", type=int, default=_D.cull_stride, help="use every n-th camera for culling"
    )
    p.add_argument(
        "--cull-max-edge",
        type=float,
        default=_D.cull_max_edge,
        help="subdivide faces to edges <= this (metres) before culling (0 = off)",
    )
    p.add_argument("--icp", action="store_true", help="ICP-align the reconstruction to the GT mesh")
    p.add_argument(
        "--recon-points", type=int, default=_D.recon_points, help="points sampled per mesh"
    )
    p.add_argument("--no-render", action="store_true", help="skip the rendering metrics")
    p.add_argument("--device", default=_D.device, help="device the map is loaded on for rendering")
    return p


def eval_trajectory(
    run_dir: Path, inputs: RunInputs, align: str, stamps: np.ndarray, est: np.ndarray
) -> tuple[dict, dict | None, np.ndarray | None]:
    """ate and rpe blocks and the GT paired with est (None if there is none)."""
    gt, source = ground_truth(run_dir, stamps, inputs)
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
    inputs: RunInputs,
    options: EvalOptions,
    stamps: np.ndarray,
    est: np.ndarray,
    gt: np.ndarray | None,
) -> dict | None:
    """The reconstruction block, None where the run has no GT mesh to compare with (see the module
    docstring), or {"unavailable": why} where the config's GT mesh is not on this machine."""
    import trimesh

    from neuv_slam.metrics.reconstruction import cull_mesh, reconstruction_metrics

    gt_mesh_path = options.gt_mesh or inputs.cfg.eval.gt_mesh
    if not gt_mesh_path:
        if inputs.cfg.data.dataset != "synthetic":  # the one dataset that ships its GT mesh
            return None
        gt_mesh_path = inputs.dataset.mesh_path
    if not options.gt_mesh and not Path(gt_mesh_path).is_file():
        # The config's default GT mesh location (e.g. Replica's culled meshes) is not there: the run
        # is still evaluated, without reconstruction metrics, and says why.
        return {"unavailable": f"GT mesh not found: {gt_mesh_path} (give --gt-mesh)"}
    for path in (run_dir / MESH, Path(gt_mesh_path)):
        if not path.is_file():
            raise ValueError(f"reconstruction: mesh not found: {path}")
    rec = trimesh.load(run_dir / MESH, force="mesh")
    gt_mesh = trimesh.load(gt_mesh_path, force="mesh")
    # Culling uses the GT cameras where they exist (NICE-SLAM), else the estimate.
    poses = gt if gt is not None and np.isfinite(gt).all(axis=(1, 2)).any() else est
    info: dict[str, Any] = {"gt_mesh": str(gt_mesh_path), "cull": options.cull}
    if options.cull != "none":
        depths = None
        if options.cull == "frustum_depth":
            depths = _Depths(inputs.dataset, dataset_frames(run_dir, stamps, inputs.dataset))
        kw = {"depths": depths, "mode": options.cull, "stride": options.cull_stride}
        intr = inputs.dataset.intrinsics
        rec, info["cull_rec"] = cull_mesh(_fine(rec, options.cull_max_edge), poses, intr, **kw)
        if not options.no_cull_gt:
            gt_mesh = _fine(gt_mesh, options.cull_max_edge)
            gt_mesh, info["cull_gt"] = cull_mesh(gt_mesh, poses, intr, **kw)
        info["cull_poses"] = "ground truth" if poses is gt else "estimated"
        info["cull_max_edge"] = options.cull_max_edge
    out = reconstruction_metrics(
        rec, gt_mesh, n_points=options.recon_points, align="icp" if options.icp else "none"
    )
    culled = (
        "no culling"
        if options.cull == "none"
        else f"reconstruction{'' if options.no_cull_gt else ' and GT'} culled ({options.cull}, "
        f"{info['cull_poses']} poses, faces first subdivided to edges <= "
        f"{options.cull_max_edge * 100:g} cm)"
        + ("; GT mesh culled beforehand" if options.no_cull_gt else "")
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


def _default_load_state(run_dir: Path, device: str):
    from neuv_slam.runs.folder import load_run

    return load_run(run_dir, device=device)


def evaluate(
    run_dir: Path,
    options: EvalOptions,
    load_state: Callable = _default_load_state,
    argv: Sequence[str] | None = None,
) -> dict:
    """Compute every metric of the run and merge them into RUN_DIR/metrics.json; returns them.

    argv: the command-line arguments the options were parsed from, recorded as the command that
    reproduces the evaluation (None for a call from Python: the options are recorded in any case).
    """
    if not (run_dir / CONFIG).is_file():
        raise ValueError(f"{run_dir}: not a run folder (no {CONFIG})")
    inputs = RunInputs(run_dir)
    start = time.perf_counter()
    out: dict[str, Any] = {}
    stamps, est = read_estimate(run_dir)
    out["ate"], rel, gt = eval_trajectory(run_dir, inputs, options.align, stamps, est)
    if rel is not None:
        out["rpe"] = rel
    recon = eval_reconstruction(run_dir, inputs, options, stamps, est, gt)
    if recon is not None:
        out["reconstruction"] = recon
    if not options.no_render:
        if not (run_dir / CHECKPOINT).is_file():
            out["rendering"] = {"available": False, "reason": f"no {CHECKPOINT} in the run folder"}
        else:
            out["rendering"] = eval_rendering(run_dir, inputs, options, stamps, est, load_state)
    out["eval"] = {  # the command as one would retype it, whoever called evaluate
        "command": None if argv is None else " ".join(["scripts/eval_run.py", *argv]),
        "options": dataclasses.asdict(options),
        "finished": time.strftime("%Y-%m-%dT%H:%M:%S"),
        "seconds": time.perf_counter() - start,
        "complete": True,
    }
    merge_metrics(run_dir, out)
    return out
