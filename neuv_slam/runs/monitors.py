"""Measurements taken while a run is going: renders whose time is excluded from the run's wall time.

`Convergence` (eval.convergence_every_s) renders the first frame's view every few seconds of run
time; `SameVolume` (eval.same_volume_every, paper Table 5) renders a frame right after its mapping
step. Both are sequential-mode only.
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path

import numpy as np
import torch

from neuv_slam.config import Config
from neuv_slam.datasets.base import RGBDDataset
from neuv_slam.datasets.frame import Frame
from neuv_slam.metrics.image import psnr
from neuv_slam.runs.folder import CONVERGENCE, read_metrics
from neuv_slam.slam.system import SlamSystem

__all__ = ["Convergence", "SameVolume"]


def _view_psnr(system: SlamSystem, c2w, frame: Frame) -> float:
    """PSNR of the map rendered at c2w (4, 4) against frame's image, all pixels, full resolution."""
    rgb, _ = system.nmap.render_image(torch.as_tensor(c2w), frame.intrinsics)
    return float(psnr(rgb.cpu().clamp(0, 1), torch.as_tensor(frame.rgb)))


class Convergence:
    """The convergence experiment: every `eval.convergence_every_s` seconds of run time, render the
    first frame's view (at its GT pose where known, so tracking error does not enter) and record its
    PSNR against the input image, into convergence.json as [{"wall_s", "psnr", "frame"}]."""

    def __init__(
        self, cfg: Config, dataset: RGBDDataset, out_dir: Path, wall_before: float = 0.0
    ) -> None:
        """wall_before: run time already spent before a resume; the points recorded until then are
        read back from convergence.json and the next render comes at the next multiple of the period."""
        self.every = cfg.eval.convergence_every_s
        self.frame = dataset[0]
        self.path = out_dir / CONVERGENCE
        self.points: list[dict] = []
        if wall_before > 0 and self.path.is_file():
            self.points = json.loads(self.path.read_text())
        self.next = self.every * (math.floor(wall_before / self.every) + 1)

    def maybe_render(self, system: SlamSystem, wall_s: float) -> float:
        """Render if a checkpoint time has passed; returns the seconds it took."""
        if wall_s < self.next:
            return 0.0
        t0 = time.perf_counter()
        pose = self.frame.c2w_gt if self.frame.c2w_gt is not None else system.traj.c2w[0]
        value = _view_psnr(system, pose, self.frame)
        self.points.append({"wall_s": wall_s, "psnr": value, "frame": self.frame.index})
        self.path.write_text(json.dumps(self.points, indent=1) + "\n")
        while self.next <= wall_s:
            self.next += self.every
        return time.perf_counter() - t0


class SameVolume:
    """Rendering under the same training volume (paper Table 5, "rendering was conducted at every
    keyframe interval"): right after the mapping step of every `eval.same_volume_every`-th
    processed frame (positions 0, n, 2n, ...), render that frame at its estimated pose and record
    its PSNR against the input image. Every method then renders after the same frames of training.
    """

    def __init__(self, cfg: Config, out_dir: Path, resume: bool) -> None:
        self.every = cfg.eval.same_volume_every
        self.mapping_every = cfg.mapping.every
        self.points: list[dict] = []
        self.render_s = 0.0
        if resume:  # the frames rendered before the interruption, saved with its outputs
            previous = read_metrics(out_dir).get("same_volume") or {}
            self.points = list(previous.get("per_frame", []))
            self.render_s = float(previous.get("render_s", 0.0))

    def maybe_render(self, system: SlamSystem, frame: Frame) -> float:
        """Render if the frame just processed is due (call after `system.process(frame)`); returns
        the seconds it took."""
        position = system.frames_done - 1
        if self.every == 0 or position % self.every:
            return 0.0
        t0 = time.perf_counter()
        value = _view_psnr(system, system.traj.c2w[-1], frame)
        mapped = position % self.mapping_every == 0
        self.points.append({"frame": frame.index, "psnr": value, "mapped": mapped})
        dt = time.perf_counter() - t0
        self.render_s += dt
        return dt

    def metrics(self) -> dict:
        values = [p["psnr"] for p in self.points]
        unmapped = ""
        if self.every % self.mapping_every:
            unmapped = (
                f"; eval.same_volume_every={self.every} is not a multiple of mapping.every="
                f"{self.mapping_every}, so frames with mapped=false were rendered after tracking only"
            )
        return {
            "psnr": float(np.mean(values)) if values else None,
            "every": self.every,
            "per_frame": self.points,
            "render_s": self.render_s,
            "protocol": f"during the run, right after the mapping step of every {self.every}-th "
            "processed frame (positions 0, n, 2n, ...), that frame rendered at full resolution at "
            "its estimated pose; PSNR of the colour clamped to [0, 1] against the input image, "
            "all pixels, mean over those frames; render time excluded from the run's wall time"
            + unmapped,
        }
