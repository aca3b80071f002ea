"""hashMV: the two-level hash voxel map (docs/conventions.md, section 2)."""

from neuv_slam.map.allocation import edge_mask, frame_points
from neuv_slam.map.hashmv import AllocResult, HashMV
from neuv_slam.map.hashtable import TensorHashTable
from neuv_slam.map.keys import CORNER_OFFSETS, pack_keys, point_keys, unpack_keys

__all__ = [
    "CORNER_OFFSETS",
    "AllocResult",
    "HashMV",
    "TensorHashTable",
    "edge_mask",
    "frame_points",
    "pack_keys",
    "point_keys",
    "unpack_keys",
]
