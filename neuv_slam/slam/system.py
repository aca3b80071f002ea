"""One SLAM system: tracker and mapper around a NeuralMap, frame by frame.

The per-frame algorithm is written once, as three steps: `track` (the frame's pose), `map` (when
`mapping_due`: integrate the frame and optimise the map, refining the pose) and `record` (book the
final pose). `process` runs the three for the sequential mode; in the two-process mode the tracker
process runs `track` (moving its motion model on with `advance`) and the mapper process `map` and
`record` (neuv_slam/runs/workers.py), so both modes run the same code.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from collections.abc import Callable

import torch

from neuv_slam.config import Config
from neuv_slam.datasets.frame import Frame
from neuv_slam.slam.guard import MAX_LOST_IN_A_ROW, TrackingGuard
from neuv_slam.slam.mapper import Mapper
from neuv_slam.slam.model_odometry import model_start
from neuv_slam.slam.neural_map import NeuralMap
from neuv_slam.slam.odometry import frame_to_frame
from neuv_slam.slam.rays import FrameData, frame_to_device
from neuv_slam.slam.tracker import Tracker, TrackResult, motion_model, predict_pose
from neuv_slam.slam.trajectory import Trajectory

__all__ = ["MIN_VALID_DEPTH_FRACTION", "SlamSystem", "initial_pose", "map_tensors"]

log = logging.getLogger("neuv_slam")

# A frame with valid depth at fewer pixels than this is not tracked nor mapped (a covered lens,
# a sensor glitch): its pose is the motion model's prediction.
MIN_VALID_DEPTH_FRACTION = 0.01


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
        self.align_ms: list[float] = []  # per frame with a point-to-SDF stage
        self.refinement_s = 0.0  # wall seconds of the final refinement (finish), over resumes
        self._last: torch.Tensor | None = None
        self._prev: torch.Tensor | None = None
        self.frames_done = 0
        # {"frame", "reason"} of the frames neither tracked nor mapped
        self.skipped: list[dict] = []
        self.guard = TrackingGuard(cfg.tracking)
        self.retries = 0
        # (depth (H, W), c2w (4, 4), frame index) of the last frame tracked and accepted, or
        # anchored: the odometry's reference (tracking.motion: odometry)
        self._reference: tuple[torch.Tensor, torch.Tensor, int] | None = None

    def to_device(self, frame: Frame, edges: bool = True) -> FrameData:
        """The frame on the system's device; edges=False for a frame that is only tracked."""
        low, high = self.cfg.map.canny_low, self.cfg.map.canny_high
        return frame_to_device(frame, self.device, low, high, edges)

    def process(self, frame: Frame) -> torch.Tensor:
        """The whole per-frame algorithm: track, map if due, record. Returns the final c2w (4, 4)."""
        fd = self.to_device(frame)
        res = self.track(fd)
        self.tracking_loss = res.loss
        c2w = res.c2w
        if self.mapping_due and res.skipped is None:
            c2w = self.map(fd, c2w)
        self.record(frame, c2w, res.iter_ms, res.skipped, res.retries, res.align_ms)
        return c2w

    def track(self, frame: FrameData) -> TrackResult:
        """The frame's pose: the anchor (initial_pose) before any frame was booked, else tracked
        against the map from the motion model's guesses (tracking.motion; odometry is measured
        from the last frame tracked and accepted, `_reference`). A frame without enough
        valid depth (MIN_VALID_DEPTH_FRACTION), or whose rays all miss the map, is skipped: its
        pose is the prediction and `skipped` says why."""
        if self._last is None:
            anchor = initial_pose(frame).to(self.device)
            self._reference = (frame.depth, anchor, frame.index)
            return TrackResult(anchor, float("nan"), 0, [])
        motion = motion_model(self.cfg.tracking)
        guess = predict_pose(self._last, self._prev, motion)
        n_valid, n_pixels = int(frame.valid.sum()), frame.valid.numel()
        if n_valid < MIN_VALID_DEPTH_FRACTION * n_pixels:
            reason = f"valid depth at {n_valid} of {n_pixels} pixels"
            return TrackResult(guess[0], float("nan"), 0, [], reason)
        if motion == "odometry" and self._reference is not None:
            depth, c2w, _ = self._reference
            moved, _ = frame_to_frame(frame.depth, depth, frame.intrinsics)
            guess = torch.cat([(c2w @ moved)[None], guess])
        res = self._guarded(
            frame, guess, prediction=guess[-1] if motion == "odometry" else guess[0]
        )
        if res.skipped is None:
            self._reference = (frame.depth, res.c2w, frame.index)
        return res

    def _guarded(
        self, frame: FrameData, guess: torch.Tensor, prediction: torch.Tensor
    ) -> TrackResult:
        """Track from the guesses (K, 4, 4); an implausible result (slam.guard) is retried from the
        other guesses (with tracking.model_start "retry", first from the frame aligned to the
        map's view from its start, slam.model_odometry), and if none gives a plausible one the
        frame is lost: skipped, at the prediction (4, 4): the motion model's, never the
        odometry's (which may have jumped with the frame)."""
        res = self.tracker.track(self.nmap, frame, guess)
        if res.skipped is not None:
            return res
        problem = self.guard.problem(res, self._last)
        iter_ms, retries, align_ms = list(res.iter_ms), 0, res.align_ms
        others = [g for g in guess if res.start is None or not torch.equal(g, res.start)]
        if problem is not None and self.cfg.tracking.model_start == "retry":
            aligned = model_start(self.nmap, frame, res.start)  # the map's view of the scene
            if aligned is not None:
                log.info("frame %d: %s; retrying from the map's view first", frame.index, problem)
                others.insert(0, aligned)
        for other in others:
            if problem is None:
                break
            retries += 1
            res = self.tracker.track(self.nmap, frame, other)
            iter_ms += res.iter_ms
            align_ms += res.align_ms
            problem = res.skipped or self.guard.problem(res, self._last)
        if problem is not None:
            self.guard.reject()
            lost = f"lost: {problem}"
            return TrackResult(
                prediction, res.loss, res.iters, iter_ms, lost, retries=retries, align_ms=align_ms
            )
        if self.guard.lost_in_a_row >= MAX_LOST_IN_A_ROW:
            log.warning(
                "frame %d: tracking taken as it is after %d lost frames in a row",
                frame.index,
                self.guard.lost_in_a_row,
            )
        ratios = self.guard.ratios(res)
        log.info(
            "frame %d: tracked in %d iterations, loss %.4g, depth residual %.2f cm (%s x their "
            "running medians), %.0f %% hits",
            frame.index,
            len(iter_ms),
            res.loss,
            100 * res.resid,
            "-" if ratios is None else f"{ratios[0]:.2f} / {ratios[1]:.2f}",
            100 * res.hits,
        )
        self.guard.accept(res)
        return dataclasses.replace(res, iter_ms=iter_ms, retries=retries, align_ms=align_ms)

    @property
    def mapping_due(self) -> bool:
        """Whether the next frame is mapped: every `mapping.every`-th frame, the first included."""
        return self.frames_done % self.cfg.mapping.every == 0

    def map(self, frame: FrameData, c2w: torch.Tensor) -> torch.Tensor:
        """Integrate the frame at pose c2w (4, 4) and run a mapping step; returns the pose as mapping
        refined it."""
        return self.mapper.step(frame, c2w)

    def record(
        self,
        frame: Frame,
        c2w: torch.Tensor,
        tracking_ms: list[float],
        skipped: str | None = None,
        retries: int = 0,
        align_ms: float = 0.0,
    ) -> None:
        """Book a finished frame with its final pose c2w (4, 4) and the times of its tracking
        iterations: the motion model, the trajectory, the frame count (checkpoints resume from it);
        skipped: why it was neither tracked nor mapped (TrackResult.skipped), if it was not;
        retries: how often its tracking was rerun from another start (TrackResult.retries);
        align_ms: its point-to-SDF stage's time (TrackResult.align_ms, 0 without one)."""
        self.retries += retries
        if skipped is not None:
            log.warning("frame %d skipped (%s): kept the predicted pose", frame.index, skipped)
            self.skipped.append({"frame": frame.index, "reason": skipped})
        self.advance(c2w)
        self.traj.append(frame, c2w, frame.c2w_gt)
        self.tracking_ms.extend(tracking_ms)
        if align_ms > 0:
            self.align_ms.append(align_ms)
        self.frames_done += 1

    def advance(self, c2w: torch.Tensor) -> None:
        """The motion model moves on to pose c2w (4, 4): it becomes the last pose, the last the
        previous one. `record` does it; the tracker process calls it alone (it books nothing)."""
        self._prev, self._last = self._last, c2w.detach()

    def motion_state(self) -> dict:
        """What the motion model knows (the last two poses, the odometry's reference), on the CPU:
        the tracker process starts from the mapper's (start_from). The mapper process tracks only
        frame 0, so its reference is kept only while it is the last frame booked; else None (the
        next frame then starts from the last pose alone)."""
        ref = self._reference
        if ref is not None and (not self.traj.indices or ref[2] != self.traj.indices[-1]):
            ref = None
        state = {"last": self._last, "prev": self._prev, "reference": ref}
        return map_tensors(state, lambda t: t.detach().cpu().clone())

    def start_from(self, state: dict) -> None:
        """Set the motion model to a motion_state(): the tracker process starts from the mapper's
        state (a fresh run after frame 0, or a checkpoint)."""
        state = map_tensors(state, lambda t: t.to(self.device))
        self._last, self._prev, self._reference = state["last"], state["prev"], state["reference"]

    def finish(self, stop: Callable[[], bool] = lambda: False) -> bool:
        """After the last frame: the global refinement over all keyframes (its length:
        Mapper.refinement_steps). Returns False if stop() paused it (Mapper.refine_keyframes;
        finish again to go on)."""
        n = self.mapper.refinement_steps()
        if n <= 0:
            return True
        log.info("final refinement: %d iterations over %d keyframes", n, len(self.mapper.keyframes))
        t0 = time.perf_counter()
        try:
            return self.mapper.refine_keyframes(n, stop)
        finally:
            self.refinement_s += time.perf_counter() - t0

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
            "align_ms": list(self.align_ms),
            "refinement_s": self.refinement_s,
            "last": self._last,
            "prev": self._prev,
            "reference": self._reference,
            "frames_done": self.frames_done,
            "field_gen": self.nmap.field.gen.get_state(),
            "skipped": list(self.skipped),
            "guard": self.guard.state_dict(),
            "retries": self.retries,
        }

    def load_state_dict(self, state: dict) -> None:
        self.nmap.load_state_dict(state["nmap"])
        self.mapper.nmap = self.nmap
        self.mapper.load_state_dict(state["mapper"])
        self.tracker.gen.set_state(state["tracker_gen"])
        self.traj = Trajectory.from_state_dict(state["traj"])
        self.tracking_ms = list(state["tracking_ms"])
        self.align_ms = list(state.get("align_ms", []))  # older checkpoints: none
        self.refinement_s = float(state.get("refinement_s", 0.0))
        self._last, self._prev = state["last"], state["prev"]
        self._reference = state["reference"]
        self.frames_done = state["frames_done"]
        self.nmap.field.gen.set_state(state["field_gen"])
        self.skipped = list(state["skipped"])
        self.guard.load_state_dict(state["guard"])
        self.retries = int(state["retries"])


def map_tensors(x, fn: Callable[[torch.Tensor], torch.Tensor]):
    """x with fn applied to every tensor in it (in dicts and tuples)."""
    if isinstance(x, torch.Tensor):
        return fn(x)
    if isinstance(x, dict):
        return {k: map_tensors(v, fn) for k, v in x.items()}
    if isinstance(x, tuple):
        return tuple(map_tensors(v, fn) for v in x)
    return x
