"""The trajectory of a run: every processed frame's pose as tracked, and the same trajectory
re-expressed on the keyframes' refined poses (Co-SLAM's practice)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from neuv_slam.datasets.frame import Frame
from neuv_slam.slam.rays import FrameData

__all__ = ["Trajectory", "on_keyframes"]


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
        """Poses as float64 tensors (a checkpoint holds no numpy objects: runs/folder.py)."""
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


def _inverse(c2w: np.ndarray) -> np.ndarray:
    out = np.eye(4)
    out[:3, :3] = c2w[:3, :3].T
    out[:3, 3] = -c2w[:3, :3].T @ c2w[:3, 3]
    return out


def on_keyframes(
    c2w: np.ndarray, indices: list[int], keyframes: dict[int, np.ndarray]
) -> np.ndarray:
    """The trajectory with every frame re-expressed relative to its nearest keyframe.

    c2w: (N, 4, 4) the poses as tracked (online), of the frames `indices` (N,); keyframes:
    {frame index: (4, 4) c2w} the keyframes' poses as mapping left them (refined in the mapping
    windows and the final refinement). A frame f whose nearest keyframe (by frame index, the
    earlier on a tie) is k gets `K_k @ inv(T_k) @ T_f`, T the online poses, K the refined ones:
    it keeps its pose relative to k, and a keyframe gets exactly its refined pose. Keyframes
    absent from `indices` are ignored; without any, the poses are returned as they are.
    Returns (N, 4, 4) float64.
    """
    out = np.array(c2w, dtype=np.float64, copy=True)
    position = {index: n for n, index in enumerate(indices)}
    kf = sorted(k for k in keyframes if k in position)
    if not kf:
        return out
    kf_arr = np.asarray(kf)
    for n, index in enumerate(indices):
        j = int(np.searchsorted(kf_arr, index))
        near = [kf_arr[i] for i in (j - 1, j) if 0 <= i < len(kf_arr)]
        k = int(min(near, key=lambda c: (abs(c - index), c)))
        refined = np.asarray(keyframes[k], dtype=np.float64)
        if index == k:
            out[n] = refined
        else:
            out[n] = refined @ _inverse(c2w[position[k]]) @ c2w[n]
    return out
