"""Loss of tracking, noticed before the mapper integrates a frame: plausibility checks of a tracked
pose against the frames tracked before it."""

from __future__ import annotations

import math
from collections import deque

import numpy as np
import torch

from neuv_slam.config import TrackingConfig
from neuv_slam.slam.tracker import TrackResult

__all__ = ["MAX_LOST_IN_A_ROW", "TrackingGuard", "pose_step"]

# The loss test compares with the last few accepted frames: the loss rises steadily while the
# camera enters space the map does not hold yet (TUM excerpt: 3x over 5 frames), a lost frame
# jumps at once.
_WINDOW = 5
_WARMUP = 5  # frames tracked before the loss test applies
# After this many lost frames in a row the next result is taken whatever it is: the camera has
# moved on, and a map that stopped growing would make every later frame look lost too.
MAX_LOST_IN_A_ROW = 3


def pose_step(a: torch.Tensor, b: torch.Tensor) -> tuple[float, float]:
    """(metres, degrees) between two c2w poses (4, 4): translation distance and rotation angle."""
    rel = torch.linalg.inv(a.double()) @ b.double()
    cos = float((torch.trace(rel[:3, :3]) - 1) / 2)
    return float(rel[:3, 3].norm()), math.degrees(math.acos(max(-1.0, min(1.0, cos))))


class TrackingGuard:
    """Judges tracked poses (tracking.lost_loss_factor, min_hits, max_step_m, max_step_deg).

    A result is implausible when its final loss exceeds `lost_loss_factor` times the median of the
    last tracked frames' and its median depth residual `lost_resid_factor` times theirs (once a
    few were tracked), when fewer than `min_hits` of its rays hit the map, or when the pose is
    further from the last frame's than a camera moves between two frames (whatever the start: an
    odometry start may have jumped too). Both at once: the loss alone
    also rises while the camera enters space the map does not hold yet, where the depth of the
    rays that hit the map still agrees. Only accepted frames feed the medians, so a run of lost
    frames cannot raise them.
    """

    def __init__(self, cfg: TrackingConfig) -> None:
        self.cfg = cfg
        self.losses: deque[float] = deque(maxlen=_WINDOW)
        self.resids: deque[float] = deque(maxlen=_WINDOW)
        self.lost_in_a_row = 0

    def problem(self, res: TrackResult, last: torch.Tensor) -> str | None:
        """Why `res` is implausible, or None (always None after MAX_LOST_IN_A_ROW lost frames).
        last: (4, 4) c2w of the frame booked before, from which the camera cannot have jumped."""
        if self.lost_in_a_row >= MAX_LOST_IN_A_ROW:
            return None
        cfg = self.cfg
        if res.hits < cfg.min_hits:
            return f"{100 * res.hits:.0f} % of the rays hit the map (< {100 * cfg.min_hits:.0f} %)"
        metres, degrees = pose_step(last, res.c2w)
        if metres > cfg.max_step_m or degrees > cfg.max_step_deg:
            return f"the pose moved {metres:.2f} m / {degrees:.1f} degrees from the last frame's"
        if cfg.lost_loss_factor > 0 and len(self.losses) >= _WARMUP:
            loss_ratio = res.loss / float(np.median(self.losses))
            resid_ratio = res.resid / max(float(np.median(self.resids)), 1e-4)
            if loss_ratio > cfg.lost_loss_factor and resid_ratio > cfg.lost_resid_factor:
                return (
                    f"loss {loss_ratio:.1f} x and depth residual {resid_ratio:.1f} x their "
                    "running medians"
                )
        return None

    def accept(self, res: TrackResult) -> None:
        """`res` was taken: its loss joins the running median."""
        self.losses.append(res.loss)
        self.resids.append(res.resid)
        self.lost_in_a_row = 0

    def reject(self) -> None:
        """The frame was lost."""
        self.lost_in_a_row += 1

    def ratios(self, res: TrackResult) -> tuple[float, float] | None:
        """res's loss and depth residual over their running medians (None before any frame)."""
        if not self.losses:
            return None
        resid = max(float(np.median(self.resids)), 1e-4)
        return res.loss / float(np.median(self.losses)), res.resid / resid

    def state_dict(self) -> dict:
        return {
            "losses": list(self.losses),
            "resids": list(self.resids),
            "lost_in_a_row": self.lost_in_a_row,
        }

    def load_state_dict(self, state: dict) -> None:
        self.losses = deque(state["losses"], maxlen=_WINDOW)
        self.resids = deque(state["resids"], maxlen=_WINDOW)
        self.lost_in_a_row = int(state["lost_in_a_row"])
