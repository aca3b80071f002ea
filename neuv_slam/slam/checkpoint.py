"""Reading a run folder back: config, map and poses, for evaluation and re-rendering."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from neuv_slam.config import Config, load_config
from neuv_slam.datasets.frame import Intrinsics
from neuv_slam.slam.system import SlamSystem

__all__ = ["RunState", "load_run"]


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
    run_dir = Path(run_dir)
    ckpt = run_dir / "checkpoint.pt"
    if not ckpt.is_file():
        raise FileNotFoundError(
            f"{run_dir}: no checkpoint.pt (run with output.save_checkpoint=true)"
        )
    cfg = load_config(run_dir / "config.yaml")
    system = SlamSystem(cfg, device)
    system.load_state_dict(torch.load(ckpt, weights_only=False, map_location=device))
    est, _ = system.traj.arrays()
    return RunState(
        cfg=cfg,
        system=system,
        indices=list(system.traj.indices),
        poses=est,
        keyframe_indices=[kf.index for kf in system.mapper.keyframes],
    )
