"""Live view and recording of a sequential run with rerun (`pip install 'neuv-slam[viewer]'`).

`open_viewer(cfg, out_dir)` gives a `NoViewer` (imports nothing from rerun, does nothing) unless
output.viewer is "rerun" (spawn the viewer; `--viewer`) or output.rerun_file is set (save a
recording, relative to the run folder; open it later with `rerun FILE`); then a `RerunViewer`. The
sequential loop calls `on_frame(system, frame)` after each frame and `close()` at the end.

Logged on the timeline "frame": the input colour and depth (at most 320 px wide: every k-th pixel)
under the camera, a Pinhole at world/camera/image with the tracked pose as world/camera's
Transform3D, the estimated and ground-truth trajectories so far, every output.viewer_render_every
frames the map rendered at that pose (at most 160 px wide: one render costs about 1 s on a CPU),
every output.viewer_voxels_every frames the centres of the allocated voxels, and the scalars
tracking/loss (the kept pose's loss) and timing/fps. What is logged is encoded and sent from
rerun's own thread; only the renders cost the loop noticeable time, hence their low rate.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import torch

from neuv_slam.config import Config
from neuv_slam.datasets.base import block_centres
from neuv_slam.datasets.frame import Frame, Intrinsics
from neuv_slam.slam.system import SlamSystem

__all__ = ["NoViewer", "RerunViewer", "open_viewer"]

LOGGED_WIDTH = 320  # input images are logged at most this wide (pixels)
RENDERED_WIDTH = 160  # and rendered views at most this wide
FPS_WINDOW = 10  # frames over which timing/fps is measured


class NoViewer:
    """The viewer when none is asked for: every call does nothing."""

    def on_frame(self, system: SlamSystem, frame: Frame) -> None:
        """After `system` processed `frame`."""

    def close(self) -> None:
        """After the last frame (or an interruption)."""


def open_viewer(cfg: Config, out_dir: Path) -> NoViewer:
    """The run's viewer (module docstring): a RerunViewer if output.viewer or rerun_file asks."""
    out = cfg.output
    if out.viewer == "off" and not out.rerun_file:
        return NoViewer()
    path = Path(out_dir) / out.rerun_file if out.rerun_file else None
    return RerunViewer(cfg, path, spawn=out.viewer == "rerun")


class RerunViewer(NoViewer):
    """Logs each frame to a rerun recording: a spawned viewer, a .rrd file, or both."""

    def __init__(self, cfg: Config, path: Path | None, spawn: bool) -> None:
        import rerun as rr

        self.rr = rr
        self.cfg = cfg.output
        self.rec = rr.RecordingStream("neuv_slam")  # a new recording id per run: runs never merge
        sinks = []
        if spawn:
            self.rec.spawn(connect=False)
            sinks.append(rr.GrpcSink())
        if path is not None:
            path.parent.mkdir(parents=True, exist_ok=True)
            sinks.append(rr.FileSink(str(path)))
        self.rec.set_sinks(*sinks)
        self._times: list[float] = []
        self._static_done = False

    def on_frame(self, system: SlamSystem, frame: Frame) -> None:
        rr, rec = self.rr, self.rec
        n = system.frames_done
        rec.set_time("frame", sequence=n - 1)
        f = frame.intrinsics.shrink_factor(LOGGED_WIDTH)
        k = frame.intrinsics.downscaled(f)
        if not self._static_done:
            self._log_camera(k)
        c2w = system.traj.c2w[-1]
        rec.log("world/camera", rr.Transform3D(translation=c2w[:3, 3], mat3x3=c2w[:3, :3]))
        rgb = block_centres(frame.rgb, f)
        rgb8 = (np.clip(rgb, 0, 1) * 255).astype(np.uint8)
        rec.log("world/camera/image/rgb", rr.Image(rgb8))
        rec.log(
            "world/camera/image/depth",
            rr.DepthImage(block_centres(frame.depth, f), meter=1.0),
        )
        self._log_trajectories(system)
        if not np.isnan(system.tracking_loss):
            rec.log("tracking/loss", rr.Scalars(system.tracking_loss))
        self._times.append(time.perf_counter())
        if len(self._times) > 1:
            window = self._times[-FPS_WINDOW - 1 :]
            rec.log("timing/fps", rr.Scalars((len(window) - 1) / (window[-1] - window[0])))
        every = self.cfg.viewer_render_every
        if every > 0 and (n - 1) % every == 0:
            self._log_render(system, frame.intrinsics, c2w)
        every = self.cfg.viewer_voxels_every
        if every > 0 and (n - 1) % every == 0:
            self._log_voxels(system)

    def _log_camera(self, k: Intrinsics) -> None:
        rr = self.rr
        pinhole = rr.Pinhole(
            image_from_camera=k.matrix(),
            resolution=[k.width, k.height],
            camera_xyz=rr.ViewCoordinates.RDF,  # OpenCV axes: x right, y down, z forward
            image_plane_distance=0.2,
        )
        self.rec.log("world/camera/image", pinhole, static=True)
        self._static_done = True

    def _log_trajectories(self, system: SlamSystem) -> None:
        rr = self.rr
        est, gt = system.traj.arrays()
        self.rec.log(
            "world/trajectory/estimate", rr.LineStrips3D([est[:, :3, 3]], colors=[220, 40, 40])
        )
        has_gt = np.isfinite(gt).all(axis=(1, 2))
        if has_gt.any():
            strip = rr.LineStrips3D([gt[has_gt, :3, 3]], colors=[40, 170, 40])
            self.rec.log("world/trajectory/ground_truth", strip)

    def _log_render(self, system: SlamSystem, k: Intrinsics, c2w: np.ndarray) -> None:
        rr = self.rr
        ks = k.downscaled(k.shrink_factor(RENDERED_WIDTH))
        with torch.no_grad():
            rgb, depth = system.nmap.render_image(torch.as_tensor(c2w), ks)
        rgb8 = (rgb.clamp(0, 1) * 255).to(torch.uint8).cpu().numpy()
        self.rec.log("render/rgb", rr.Image(rgb8))
        self.rec.log("render/depth", rr.DepthImage(depth.cpu().numpy(), meter=1.0))

    def _log_voxels(self, system: SlamSystem) -> None:
        rr, hmv = self.rr, system.nmap.hmv
        for name, keys, size in (
            ("sparse", hmv.sparse_keys, hmv.voxel_size),
            ("dense", hmv.dense_keys, hmv.dense_size),
        ):
            centres = (keys.cpu().double().numpy() + 0.5) * size
            self.rec.log(f"world/voxels/{name}", rr.Points3D(centres, radii=size / 4))

    def close(self) -> None:
        self.rec.flush()
        self.rec.disconnect()
