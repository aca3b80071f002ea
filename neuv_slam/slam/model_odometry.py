"""Frame-to-model RGB-D odometry: a tracking start from the map's own view of the scene.

The map is rendered at a guess pose at low resolution (``NeuralMap.render_image``), and Open3D's
multi-scale hybrid RGB-D odometry (photometric and point-to-plane terms on an image pyramid,
``open3d.t.pipelines.odometry.rgbd_odometry_multi_scale``) aligns the frame to that view. The
pyramid and the colour term are what widen the basin: from 6 cm / 6 degrees the rendering loss
alone slides away along walls, where depth does not constrain the pose, in 7 of 12 starts; from
this start 1 of 12 (docs/results.md, "2026-12-17 (small hours, later)"). The result is only a
start: the tracker scores it on the frame's rays against its other starts and refines the best.

It costs one render of the view (``MAX_WIDTH`` px wide at most) per call, which is why it is
optional (``tracking.model_start``).
"""

from __future__ import annotations

import numpy as np
import torch

from neuv_slam.datasets.base import downscale_rgbd
from neuv_slam.slam.neural_map import NeuralMap
from neuv_slam.slam.rays import FrameData

__all__ = ["MAX_WIDTH", "MIN_RENDERED", "model_start", "require_open3d"]

# Iterations per pyramid level, coarse to fine (Open3D's order): three levels of a 160 px view.
LEVEL_ITERS = (20, 10, 5)
# The view is rendered at most this wide: wide enough for three pyramid levels, cheap enough for
# a retry (a 160 x 120 view of the TUM excerpt's map: about 0.5 s on one CPU core).
MAX_WIDTH = 160
# A view with fewer rendered pixels than this share of its area holds too little of the map to
# align to (the guess looks away from it).
MIN_RENDERED = 0.1


def require_open3d(key: str):
    """The open3d module, or ImportError naming the config key that needs it."""
    try:
        import open3d
    except ImportError as e:
        raise ImportError(
            f"{key} needs open3d, which is not installed: pip install open3d-cpu (or the eval extra)"
        ) from e
    return open3d


def _rgbd(o3d, rgb: np.ndarray, depth: np.ndarray):
    color = o3d.t.geometry.Image(o3d.core.Tensor(np.ascontiguousarray(rgb, dtype=np.float32)))
    z = o3d.t.geometry.Image(o3d.core.Tensor(np.ascontiguousarray(depth, dtype=np.float32)))
    return o3d.t.geometry.RGBDImage(color, z)


def model_start(nmap: NeuralMap, frame: FrameData, c2w: torch.Tensor) -> torch.Tensor | None:
    """The pose (4, 4) c2w of the frame aligned to the map's view from guess c2w (4, 4), or None
    where the view holds too little of the map (MIN_RENDERED) or the odometry found no overlap.

    The frame is shrunk as the dataset loaders do (datasets.base.downscale_rgbd) to the view's
    size.
    """
    o3d = require_open3d("tracking.model_start")
    f = frame.intrinsics.shrink_factor(MAX_WIDTH)
    k = frame.intrinsics.downscaled(f) if f > 1 else frame.intrinsics
    rgb_view, depth_view = nmap.render_image(c2w, k)
    depth_view = depth_view.cpu().numpy()
    if (depth_view > 0).mean() < MIN_RENDERED:
        return None
    rgb = frame.rgb.cpu().numpy()
    depth = frame.depth.cpu().numpy()
    if f > 1:
        rgb, depth = downscale_rgbd(rgb, depth, f)
    odometry = o3d.t.pipelines.odometry
    result = odometry.rgbd_odometry_multi_scale(
        _rgbd(o3d, rgb, depth),
        _rgbd(o3d, rgb_view.cpu().numpy(), depth_view),
        o3d.core.Tensor(k.matrix()),
        o3d.core.Tensor(np.eye(4)),
        1.0,  # depth in metres
        float(max(depth.max(), depth_view.max())) + 1.0,
        [odometry.OdometryConvergenceCriteria(n) for n in LEVEL_ITERS],
        odometry.Method.Hybrid,
    )
    moved = torch.as_tensor(result.transformation.numpy(), dtype=c2w.dtype, device=c2w.device)
    if result.fitness <= 0 or not bool(torch.isfinite(moved).all()):
        return None
    # The transformation maps the frame's camera coordinates into the view's.
    return c2w @ moved
