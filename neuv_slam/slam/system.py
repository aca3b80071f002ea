"""One SLAM system: tracker and mapper around a NeuralMap, frame by frame.

The per-frame algorithm is written once, as three steps: `track` (the frame's pose), `map` (when
`mapping_due`: integrate the frame and optimise the map, refining the pose) and `record` (book the
final pose). `process` runs the three for the sequential mode; in the two-process mode the tracker
process runs `track` (moving its motion model on with `advance`) and the mapper process `map` and
`record` (neuv_slam/runs/workers.py), so both modes run the same code.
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
from neuv_slam.slam.tracker import Tracker, TrackResult, predict_pose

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


def initial_pose(frame: Frame | FrameData) -> torch.Tensor:
    """The first frame anchors the map: at its GT pose where there is one (the NICE-SLAM/Vox-Fusion
    protocol, so meshes compare with GT meshes without alignment), else at the identity. (4, 4) float32."""
    if frame.c2w_gt is not None:
        return torch.as_tensor(frame.c2w_gt, dtype=torch.float32)
    return torch.eye(4)


class SlamSystem:
    """Tracker + mapper + map on one device."""

    def __init__(self, cfg: Config, device: torch.device | str) -> None:
        self.cfg = cfg
        self.device = torch.device(device)
        self.nmap = NeuralMap.build(cfg, self.device)
        self.tracker = Tracker(cfg.tracking, cfg.loss, cfg.seed)
        self.mapper = Mapper(self.nmap, cfg.mapping, cfg.map, cfg.loss, cfg.seed)
        self.traj = Trajectory()
        self.tracking_loss = float("nan")  # the last frame's tracking loss (NaN: not tracked)
        self.tracking_ms: list[float] = []
        self._last: torch.Tensor | None = None
        self._prev: torch.Tensor | None = None
        self.frames_done = 0

    def to_device(self, frame: Frame) -> FrameData:
        return frame_to_device(frame, self.device, self.cfg.map.canny_low, self.cfg.map.canny_high)

    def process(self, frame: Frame) -> torch.Tensor:
        """The whole per-frame algorithm: track, map if due, record. Returns the final c2w (4, 4)."""
        fd = self.to_device(frame)
        res = self.track(fd)
        self.tracking_loss = res.loss
        c2w = self.map(fd, res.c2w) if self.mapping_due else res.c2w
        self.record(frame, c2w, res.iter_ms)
        return c2w

    def track(self, frame: FrameData) -> TrackResult:
        """The frame's pose: the anchor (initial_pose) before any frame was booked, else tracked
        against the map from the motion model's guess (tracking.motion)."""
        if self._last is None:
            return TrackResult(initial_pose(frame).to(self.device), float("nan"), 0, [])
        guess = predict_pose(self._last, self._prev, self.cfg.tracking.motion)
        return self.tracker.track(self.nmap, frame, guess)

    @property
    def mapping_due(self) -> bool:
        """Whether the next frame is mapped: every `mapping.every`-th frame, the first included."""
        return self.frames_done % self.cfg.mapping.every == 0

    def map(self, frame: FrameData, c2w: torch.Tensor) -> torch.Tensor:
        """Integrate the frame at pose c2w (4, 4) and run a mapping step; returns the pose as mapping
        refined it."""
        return self.mapper.step(frame, c2w)

    def record(self, frame: Frame, c2w: torch.Tensor, tracking_ms: list[float]) -> None:
        """Book a finished frame with its final pose c2w (4, 4) and the times of its tracking
        iterations: the motion model, the trajectory, the frame count (checkpoints resume from it)."""
        self.advance(c2w)
        self.traj.append(frame, c2w, frame.c2w_gt)
        self.tracking_ms.extend(tracking_ms)
        self.frames_done += 1

    def advance(self, c2w: torch.Tensor) -> None:
        """The motion model moves on to pose c2w (4, 4): it becomes the last pose, the last the
        previous one. `record` does it; the tracker process calls it alone (it books nothing)."""
        self._prev, self._last = self._last, c2w.detach()

    def start_from(self, last: torch.Tensor, prev: torch.Tensor | None) -> None:
        """Set the motion model's last two poses (4, 4): the tracker process starts from the
        mapper's state (a fresh run after frame 0, or a checkpoint)."""
        self._last = last.detach().to(self.device)
        self._prev = None if prev is None else prev.detach().to(self.device)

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
            "field_gen": self.nmap.field.gen.get_state(),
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
        self.nmap.field.gen.set_state(state["field_gen"])
