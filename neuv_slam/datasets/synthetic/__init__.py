"""The built-in synthetic scene: `scene` (what it is made of, and a ray-cast renderer), `generator`
(layout, camera path, generation into a cache) and `dataset` (its loader, `data.dataset: synthetic`)."""

from neuv_slam.datasets.synthetic.dataset import SyntheticDataset
from neuv_slam.datasets.synthetic.generator import (
    DEPTH_SCALE,
    CameraPath,
    generate_scene,
    make_scene,
    scene_key,
    synthetic_intrinsics,
)

__all__ = [
    "DEPTH_SCALE",
    "CameraPath",
    "SyntheticDataset",
    "generate_scene",
    "make_scene",
    "scene_key",
    "synthetic_intrinsics",
]
