"""VDF: per-vertex SDF and colour features of the hashMV map (docs/conventions.md, section 3)."""

from neuv_slam.field.interp import interpolate, interpolate_corners, trilinear_weights
from neuv_slam.field.storage import grow_parameter, grown_capacity
from neuv_slam.field.vdf import ColorDecoder, SdfActivation, VoxelField, sdf_from_depth

__all__ = [
    "ColorDecoder",
    "SdfActivation",
    "VoxelField",
    "grow_parameter",
    "grown_capacity",
    "interpolate",
    "interpolate_corners",
    "sdf_from_depth",
    "trilinear_weights",
]
