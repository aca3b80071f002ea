"""The run folder: every file name, metrics.json, the completion flag, checkpoints, a run read back.

    config.yaml                          resolved config (+ git commit, command), written by the CLI
    log.txt                              the run's log
    traj_est.tum, traj_est.txt           estimate, TUM format and one 4x4 c2w per line: every frame
                                         re-expressed on its nearest keyframe's refined pose
    traj_online.tum                      estimate as tracked online (each frame's pose when booked)
    traj_gt.tum                          ground truth of the processed frames, where it exists
    mesh.ply                             coloured marching-cubes mesh
    checkpoint.pt                        everything needed to resume or re-render
    metrics.json                         frames, ate, timing, memory (+ "complete": true once finished)
    convergence.json                     the convergence experiment's points (eval.convergence_every_s)
    plots/trajectory.png, plots/render_*.png

The names are a user contract; every module reads them from here. A folder whose metrics.json lacks
`"complete": true` is not a finished run.

A checkpoint holds only tensors, numbers, strings, None, lists and dicts, and is read with
`torch.load(weights_only=True)`, so a crafted file cannot run code on `--resume` (a pickle that
asks for any other object is refused with CheckpointError).
"""

from __future__ import annotations

import io
import json
import os
import pickle
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from neuv_slam.config import Config, load_config
from neuv_slam.datasets.frame import Intrinsics
from neuv_slam.slam.system import SlamSystem

__all__ = [
    "CHECKPOINT",
    "CONFIG",
    "CONVERGENCE",
    "LOG",
    "MESH",
    "METRICS",
    "PLOTS",
    "TRAJ_EST_TUM",
    "TRAJ_EST_TXT",
    "TRAJ_GT_TUM",
    "TRAJ_ONLINE_TUM",
    "CheckpointError",
    "Interrupted",
    "RunFailed",
    "RunState",
    "is_complete",
    "load_checkpoint",
    "load_run",
    "merge_metrics",
    "read_metrics",
    "save_checkpoint",
]

CONFIG = "config.yaml"
LOG = "log.txt"
TRAJ_EST_TUM = "traj_est.tum"
TRAJ_EST_TXT = "traj_est.txt"
TRAJ_GT_TUM = "traj_gt.tum"
TRAJ_ONLINE_TUM = "traj_online.tum"
MESH = "mesh.ply"
CHECKPOINT = "checkpoint.pt"
METRICS = "metrics.json"
CONVERGENCE = "convergence.json"
PLOTS = "plots"


class Interrupted(RuntimeError):
    """The run was stopped by SIGINT or SIGTERM after writing its partial outputs and checkpoint."""


class RunFailed(RuntimeError):
    """The run stopped on an error after writing its outputs so far and a checkpoint: the message
    names the frame, its files and the cause, and says how to continue (`--resume`)."""


def read_metrics(run_dir: Path) -> dict:
    """The run folder's metrics.json ({} when there is none yet)."""
    path = Path(run_dir) / METRICS
    try:
        return json.loads(path.read_text()) if path.is_file() else {}
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: not valid JSON ({e})") from e


def merge_metrics(run_dir: Path, update: dict) -> dict:
    """Merge `update` into metrics.json key by key (other tools' keys are kept)."""
    path = Path(run_dir) / METRICS
    data = read_metrics(run_dir)
    data.update(update)
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(data, indent=2, default=float) + "\n")
    tmp.replace(path)
    return data


def is_complete(run_dir: Path) -> bool:
    """Whether the run folder holds a finished run (metrics.json with "complete": true)."""
    path = Path(run_dir) / METRICS
    if not path.is_file():
        return False
    try:
        return json.loads(path.read_text()).get("complete") is True
    except json.JSONDecodeError:
        return False


class CheckpointError(ValueError):
    """A checkpoint that cannot be read safely: truncated, corrupt, or holding pickled objects."""


def save_checkpoint(state: dict, path: str | Path) -> None:
    """Write `state` to `path` through a temporary file renamed over it, so that a crash while
    writing leaves the previous checkpoint intact."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    torch.save(state, tmp)
    os.replace(tmp, path)


def load_checkpoint(source: str | Path | bytes, map_location: torch.device | str = "cpu") -> dict:
    """Read a checkpoint (a path, or the bytes of one) with `weights_only=True`.

    Raises CheckpointError naming the file when it cannot be read or asks to unpickle anything
    but tensors and plain containers (a crafted or foreign file, or one from before 2026-12-17,
    when checkpoints still pickled classes).
    """
    name = "the checkpoint received" if isinstance(source, bytes) else str(source)
    f = io.BytesIO(source) if isinstance(source, bytes) else source
    try:
        state = torch.load(f, weights_only=True, map_location=map_location)
    except pickle.UnpicklingError as e:
        lines = [ln for ln in str(e).splitlines() if "Unpickler error" in ln] or [type(e).__name__]
        raise CheckpointError(
            f"{name}: refused, it holds objects other than tensors and plain containers "
            f"({lines[0].strip()}); it may be crafted, or written before 2026-12-17"
        ) from e
    except (RuntimeError, EOFError, OSError, ValueError) as e:
        raise CheckpointError(f"{name}: not a readable checkpoint ({e})") from e
    if not isinstance(state, dict):
        raise CheckpointError(f"{name}: not a checkpoint (holds {type(state).__name__})")
    return state


@dataclass
class RunState:
    """A finished (or interrupted) run: `poses` (N, 4, 4) c2w of the processed frames, in order."""

    cfg: Config
    system: SlamSystem
    indices: list[int]
    poses: np.ndarray
    keyframe_indices: list[int]

    def render(self, c2w: np.ndarray | torch.Tensor, intrinsics: Intrinsics):
        """Render a view: c2w (4, 4). Returns numpy rgb (H, W, 3) in [0, 1] and z-depth (H, W) metres."""
        rgb, depth = self.system.nmap.render_image(torch.as_tensor(c2w), intrinsics)
        return rgb.cpu().numpy(), depth.cpu().numpy()


def load_run(run_dir: str | Path, device: str = "cpu") -> RunState:
    """The run's config, map and poses from its checkpoint, on `device`."""
    run_dir = Path(run_dir)
    ckpt = run_dir / CHECKPOINT
    if not ckpt.is_file():
        raise FileNotFoundError(
            f"{run_dir}: no {CHECKPOINT} (run with output.save_checkpoint=true)"
        )
    cfg = load_config(run_dir / CONFIG)
    system = SlamSystem(cfg, device)
    system.load_state_dict(load_checkpoint(ckpt, device))
    est, _ = system.traj.arrays()
    return RunState(
        cfg=cfg,
        system=system,
        indices=list(system.traj.indices),
        poses=est,
        keyframe_indices=[kf.index for kf in system.mapper.keyframes],
    )
