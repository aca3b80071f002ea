"""One SLAM system in one process: tracker and mapper around a shared NeuralMap, frame by frame.

`SlamSystem.process` is the whole per-frame algorithm; the sequential pipeline calls it in a loop and
the two-process pipeline splits it between a tracker and a mapper process.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np
import torch

from neuv_slam.config import Config
from neuv_slam.datasets.frame import Frame
from neuv_slam.slam.mapper import Mapper
from neuv_slam.slam.neural_map import NeuralMap
from neuv_slam.slam.rays import FrameData, frame_to_device
from neuv_slam.slam.tracker import Tracker, predict_pose

__all__ = ["SlamSystem", "Trajectory", "initial_pose"]

log = logging.getLogger("neuv_slam")


@dataclass
class Trajectory:
    """Poses of the processed frames as tracked, in processing order.

    A tracked pose is the camera's at its depth image's time (tracking is decided by depth);
    `outputs.estimate_arrays` gives what the trajectory files hold (with output.retime_trajectory,
    the poses moved to the colour timestamps).
    depth_timestamps holds NaN for frames of checkpoints written before it was recorded.
    """

    indices: list[int] = field(default_factory=list)
    timestamps: list[float] = field(default_factory=list)
    c2w: list[np.ndarray] = field(default_factory=list)  # (4, 4) float64 each
    gt: list[np.ndarray | None] = field(default_factory=list)
    depth_timestamps: list[float] = field(default_factory=list)

    def append(self, frame: Frame | FrameData, c2w: torch.Tensor, gt: np.ndarray | None) -> None:
        self.indices.append(frame.index)
        self.timestamps.append(frame.timestamp)
        self.depth_timestamps.append(frame.depth_timestamp)
        self.c2w.append(c2w.detach().cpu().double().numpy())
        self.gt.append(gt)

    def arrays(self) -> tuple[np.ndarray, np.ndarray]:
        """(N, 4, 4) estimates and (N, 4, 4) GT with NaN rows where GT is missing."""
        est = np.stack(self.c2w) if self.c2w else np.zeros((0, 4, 4))
        nan = np.full((4, 4), np.nan)
        gt = np.stack([nan if g is None else g for g in self.gt]) if self.gt else est.copy()
        return est, gt

    def state_dict(self) -> dict:
        """Poses as float64 tensors (a checkpoint holds no numpy objects: checkpoint.py)."""
        return dict(
            indices=list(self.indices),
            timestamps=list(self.timestamps),
            c2w=[torch.from_numpy(p) for p in self.c2w],
            gt=[None if g is None else torch.from_numpy(np.asarray(g)) for g in self.gt],
            depth_timestamps=list(self.depth_timestamps),
        )

    @classmethod
    def from_state_dict(cls, state: dict) -> Trajectory:
        state = dict(state)
        state.setdefault("depth_timestamps", [float("nan")] * len(state["timestamps"]))
        state["c2w"] = [np.asarray(p.cpu(), dtype=np.float64) for p in state["c2w"]]
        state["gt"] = [None if g is None else np.asarray(g.cpu()) for g in state["gt"]]
        return cls(**state)


def initial_pose(frame: Frame) -> torch.Tensor:
    """The first frame anchors the map: at its GT pose where there is one (the NICE-SLAM/Vox-Fusion
    protocol, so meshes compare with GT meshes without alignment), else at the identity."""
    if frame.c2w_gt is not None:
        return torch.as_tensor(frame.c2w_gt, dtype=torch.float32)
    return torch.eye(4)


class SlamSystem:
    """Tracker + mapper + map on one device."""

    def __init__(self, cfg: Config, device: torch.device | str) -> None:
        self.cfg = cfg
        self.device = torch.device(device)
        torch.manual_seed(cfg.seed)
        self.nmap = NeuralMap.build(cfg, self.device)
        self.tracker = Tracker(cfg.tracking, cfg.loss, cfg.seed)
        self.mapper = Mapper(self.nmap, cfg.mapping, cfg.map, cfg.loss, cfg.seed)
        self.traj = Trajectory()
        self.tracking_ms: list[float] = []
        self._last: torch.Tensor | None = None
        self._prev: torch.Tensor | None = None
        self.frames_done = 0

    def to_device(self, frame: Frame) -> FrameData:
        return frame_to_device(frame, self.device, self.cfg.map.canny_low, self.cfg.map.canny_high)

    def process(self, frame: Frame) -> torch.Tensor:
        """Track (except the first frame), then map every `mapping.every` frames. Returns c2w (4, 4)."""
        fd = self.to_device(frame)
        if self._last is None:
            c2w = initial_pose(frame).to(self.device)
        else:
            guess = predict_pose(self._last, self._prev, self.cfg.tracking.motion)
            res = self.tracker.track(self.nmap, fd, guess)
            self.tracking_ms.extend(res.iter_ms)
            c2w = res.c2w
        if self.frames_done % self.cfg.mapping.every == 0:
            c2w = self.mapper.step(fd, c2w)
        self.record(frame, c2w)
        return c2w

    def record(self, frame: Frame, c2w: torch.Tensor) -> None:
        """Book a finished frame with its final pose c2w (4, 4): the motion model's last two poses,
        the trajectory, the frame count. `process` ends with it; the two-process mapper, whose poses
        come from the tracker process, calls it per frame, so checkpoints resume in either mode."""
        self._prev, self._last = self._last, c2w.detach()
        self.traj.append(frame, c2w, frame.c2w_gt)
        self.frames_done += 1

    def finish(self) -> None:
        """After the last frame: the global refinement over all keyframes (mapping.final_iters)."""
        n = self.cfg.mapping.final_iters
        if n > 0:
            log.info(
                "final refinement: %d iterations over %d keyframes", n, len(self.mapper.keyframes)
            )
        self.mapper.refine_keyframes(n)

    @property
    def last_pose(self) -> torch.Tensor | None:
        """c2w (4, 4) of the last recorded frame (None before the first)."""
        return self._last

    @property
    def prev_pose(self) -> torch.Tensor | None:
        """c2w (4, 4) of the frame recorded before it (None before the second)."""
        return self._prev

    def state_dict(self) -> dict:
        return {
            "nmap": self.nmap.state_dict(),
            "mapper": self.mapper.state_dict(),
            "tracker_gen": self.tracker.gen.get_state(),
            "traj": self.traj.state_dict(),
            "tracking_ms": list(self.tracking_ms),
            "last": self._last,
            "prev": self._prev,
            "frames_done": self.frames_done,
            "torch_rng": torch.get_rng_state(),
        }

    def load_state_dict(self, state: dict) -> None:
        self.nmap.load_state_dict(state["nmap"])
        self.mapper.nmap = self.nmap
        self.mapper.load_state_dict(state["mapper"])
        self.tracker.gen.set_state(state["tracker_gen"])
        self.traj = Trajectory.from_state_dict(state["traj"])
        self.tracking_ms = list(state["tracking_ms"])
        self._last, self._prev = state["last"], state["prev"]
        self.frames_done = state["frames_done"]
        torch.set_rng_state(state["torch_rng"])
