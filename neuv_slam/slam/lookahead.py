"""Frame-to-frame odometry one frame ahead, in a background thread (tracking.odometry_ahead).

The odometry start of tracking (tracking.motion: odometry) depends only on two depth images, the
frame's and its reference's (the last frame tracked and accepted, usually the one before). So while
frame i is tracked and mapped, a worker thread can already measure frame i + 1 against frame i:
when frame i + 1 comes, its odometry is there. torch releases the GIL inside its operations, so
the two threads compute in parallel on two cores; the values are the same as measured inline (the
same function of the same depth images). Where the reference turns out to be another frame (frame i
was lost or had no depth), `SlamSystem.track` measures inline as before.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass

import torch

from neuv_slam.datasets.frame import Frame
from neuv_slam.slam.odometry import frame_to_frame

__all__ = ["AheadOdometry", "odometry_ahead"]


@dataclass
class AheadOdometry:
    """A frame's odometry against the dataset frame `reference`, measured in the background."""

    reference: int
    future: Future  # -> frame_to_frame's (T (4, 4), fraction of points matched)

    def motion(self) -> torch.Tensor:
        """T (4, 4): frame_to_frame(this frame's depth, the reference's depth)[0]; waits for it."""
        return self.future.result()[0]


def _measure(frame: Frame, reference: Frame, device: torch.device | str):
    def depth(f: Frame) -> torch.Tensor:  # as frame_to_device makes FrameData.depth
        return torch.as_tensor(f.depth, dtype=torch.float32, device=device)

    return frame_to_frame(depth(frame), depth(reference), frame.intrinsics)


def odometry_ahead(
    frames: Iterable[Frame], device: torch.device | str
) -> Iterator[tuple[Frame, AheadOdometry | None]]:
    """(frame, its odometry against the frame before it, or None for the first) for each frame.

    Reads one frame ahead of the consumer: frame i + 1's odometry starts when frame i is handed
    out. A loading error of frame i + 1 is raised after frame i is handed out, where the consumer
    asks for frame i + 1, so that it is blamed on the right frame."""
    it = iter(frames)
    pool = ThreadPoolExecutor(1, thread_name_prefix="odometry-ahead")
    try:
        cur = next(it, None)
        cur_ahead = None
        while cur is not None:
            try:
                nxt = next(it, None)
            except Exception:
                yield cur, cur_ahead
                raise
            nxt_ahead = None
            if nxt is not None:
                nxt_ahead = AheadOdometry(cur.index, pool.submit(_measure, nxt, cur, device))
            yield cur, cur_ahead
            cur, cur_ahead = nxt, nxt_ahead
    finally:
        pool.shutdown(wait=True, cancel_futures=True)
        close = getattr(it, "close", None)
        if close is not None:
            close()
