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
    last tracked frames' (once a few were), when fewer than `min_hits` of its rays hit the map, or
    when the optimisation moved the pose further than a camera moves between two frames. The
    losses of accepted frames only feed the median, so a run of lost frames cannot raise it.
    """

    def __init__(self, cfg: TrackingConfig) -> None:
        self.cfg = cfg
        self.losses: deque[float] = deque(maxlen=_WINDOW)
        self.lost_in_a_row = 0

    def problem(self, res: TrackResult) -> str | None:
        """Why `res` is implausible, or None (always None after MAX_LOST_IN_A_ROW lost frames)."""
        if self.lost_in_a_row >= MAX_LOST_IN_A_ROW:
            return None
        cfg = self.cfg
        if res.hits < cfg.min_hits:
            return f"{100 * res.hits:.0f} % of the rays hit the map (< {100 * cfg.min_hits:.0f} %)"
        if res.start is not None:
            metres, degrees = pose_step(res.start, res.c2w)
            if metres > cfg.max_step_m or degrees > cfg.max_step_deg:
                return f"the pose moved {metres:.2f} m / {degrees:.1f} degrees while tracking"
        if cfg.lost_loss_factor > 0 and len(self.losses) >= _WARMUP:
            median = float(np.median(self.losses))
            if res.loss > cfg.lost_loss_factor * median:
                return f"loss {res.loss:.3g} is {res.loss / median:.1f} x the running median"
        return None

    def accept(self, res: TrackResult) -> None:
        """`res` was taken: its loss joins the running median."""
        self.losses.append(res.loss)
        self.lost_in_a_row = 0

    def reject(self) -> None:
        """The frame was lost."""
        self.lost_in_a_row += 1

    def ratio(self, loss: float) -> float | None:
        """loss / the running median (None before any frame was accepted)."""
        return loss / float(np.median(self.losses)) if self.losses else None

    def state_dict(self) -> dict:
        return {"losses": list(self.losses), "lost_in_a_row": self.lost_in_a_row}

    def load_state_dict(self, state: dict) -> None:
        self.losses = deque(state["losses"], maxlen=_WINDOW)
        self.lost_in_a_row = int(state["lost_in_a_row"])
