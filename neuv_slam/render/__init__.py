"""Ray-voxel sampling, SDF volume rendering and the rendering losses (docs/conventions.md, section 4)."""

from neuv_slam.render.intervals import RayIntervals, ray_intervals
from neuv_slam.render.losses import (
    LossWeights,
    color_l1,
    color_mse,
    depth_l1,
    free_space_loss,
    sdf_loss,
    total_loss,
)
from neuv_slam.render.raycast import LatticeSegments, lattice_segments, pack_valid, split_segments
from neuv_slam.render.sampling import (
    PackedSamples,
    RaySamples,
    gather_packed,
    packed_index,
    packed_samples,
    sample_rays,
)
from neuv_slam.render.volume import (
    RenderOut,
    first_crossing,
    first_crossing_packed,
    render_packed,
    render_rays,
    render_samples,
    sdf_weights,
)

__all__ = [
    "LatticeSegments",
    "LossWeights",
    "PackedSamples",
    "RayIntervals",
    "RaySamples",
    "RenderOut",
    "color_l1",
    "color_mse",
    "depth_l1",
    "first_crossing",
    "first_crossing_packed",
    "free_space_loss",
    "gather_packed",
    "lattice_segments",
    "pack_valid",
    "packed_index",
    "packed_samples",
    "ray_intervals",
    "render_packed",
    "render_rays",
    "render_samples",
    "sample_rays",
    "sdf_loss",
    "sdf_weights",
    "split_segments",
    "total_loss",
]
