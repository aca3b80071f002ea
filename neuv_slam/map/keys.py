"""Integer voxel keys of the hashMV lattice and their int64 packing (docs/conventions.md, section 2).

A key is an int64 triple ``(i, j, k)``; negative values are allowed and there are no scene bounds other than
the packing range. Packing puts 21 bits per axis into one non-negative int64 (``x + 2**20`` in bits 42-62,
``y`` in 21-41, ``z`` in 0-20), so ``-1`` never is a packed key and hash tables can use it as the empty marker.
"""

from __future__ import annotations

import functools

import torch

__all__ = [
    "CORNER_OFFSETS",
    "KEY_BIAS",
    "KEY_BITS",
    "MAX_ABS_KEY",
    "cell_and_octant",
    "out_of_range",
    "pack_keys",
    "pack_or_absent",
    "pack_unchecked",
    "point_keys",
    "unique_first",
    "unpack_keys",
    "weighted_sum3",
]

KEY_BITS = 21
KEY_BIAS = 1 << (KEY_BITS - 1)
# Symmetric range +-(2**20 - 1), as documented in the conventions.
MAX_ABS_KEY = KEY_BIAS - 1
_MASK = (1 << KEY_BITS) - 1
# The biased fields do not overlap, so ((x + B) << 42) | ((y + B) << 21) | (z + B) equals
# x * 2**42 + y * 2**21 + z + _PACKED_BIAS, one weighted sum (cheaper than three shifts and ors).
_PACKED_BIAS = (KEY_BIAS << (2 * KEY_BITS)) | (KEY_BIAS << KEY_BITS) | KEY_BIAS

# Corner c of a unit cell sits at offset (ox, oy, oz) with c = 4*ox + 2*oy + oz.
CORNER_OFFSETS = torch.tensor(
    [[ox, oy, oz] for ox in (0, 1) for oy in (0, 1) for oz in (0, 1)], dtype=torch.int64
)


@functools.lru_cache(maxsize=16)
def _weights(device: torch.device, bits: int) -> torch.Tensor:
    return torch.tensor([1 << (2 * bits), 1 << bits, 1], dtype=torch.int64, device=device)


def weighted_sum3(ijk: torch.Tensor, bits: int) -> torch.Tensor:
    """ijk[:, 0] * 2**(2 bits) + ijk[:, 1] * 2**bits + ijk[:, 2]: (N, 3) int64 -> (N,) int64."""
    return (ijk * _weights(ijk.device, bits)).sum(dim=1)


def out_of_range(x: torch.Tensor, limit: float) -> bool:
    """Whether any entry of x lies outside [-limit, limit] (NaN counts as outside). One reduction."""
    lo, hi = torch.aminmax(x)
    return not (bool(lo >= -limit) and bool(hi <= limit))


def pack_unchecked(ijk: torch.Tensor) -> torch.Tensor:
    """``pack_keys`` without the range check, for callers that have checked the range already."""
    return weighted_sum3(ijk, KEY_BITS) + _PACKED_BIAS


def pack_keys(ijk: torch.Tensor) -> torch.Tensor:
    """Pack integer keys into int64.

    ijk: (N, 3) int64 lattice coordinates, each in [-(2**20 - 1), 2**20 - 1].
    Returns (N,) int64 packed keys, all >= 0. Raises ValueError for coordinates out of range.
    """
    if ijk.dim() != 2 or ijk.shape[1] != 3 or ijk.dtype != torch.int64:
        raise ValueError(
            f"pack_keys: expected (N, 3) int64 keys, got shape {tuple(ijk.shape)} dtype {ijk.dtype}"
        )
    if ijk.numel() and out_of_range(ijk, MAX_ABS_KEY):
        bad = ijk[(ijk.abs() > MAX_ABS_KEY).any(dim=1)][0].tolist()
        raise ValueError(
            f"pack_keys: key {bad} outside the packable range +-{MAX_ABS_KEY} per axis "
            f"({KEY_BITS} bits per axis)"
        )
    return pack_unchecked(ijk)


def pack_or_absent(ijk: torch.Tensor, in_range: bool = False) -> torch.Tensor:
    """Packed keys for lookups: (N, 3) int64 -> (N,) int64, -1 (never a packed key) for rows beyond
    the packable range, which therefore read as absent. ``in_range`` skips the range check."""
    if in_range or ijk.numel() == 0 or not out_of_range(ijk, MAX_ABS_KEY):
        return pack_unchecked(ijk)
    ok = (ijk.abs() <= MAX_ABS_KEY).all(dim=1)
    packed = torch.full((ijk.shape[0],), -1, dtype=torch.int64, device=ijk.device)
    packed[ok] = pack_unchecked(ijk[ok])
    return packed


# A packed dense key keeps each axis' parity in bits 42, 21 and 0 (the bias 2**20 is even). Clearing
# them gives pack(2 * (key >> 1)), the dense key of octant 0 of the enclosing sparse cell (that cell's
# key in HashMV's cell table). Multiplying the three bits by _GATHER moves them, carry-free, to bits
# 63, 62, 61, so one shift reads the octant index 4*ox + 2*oy + oz (CORNER_OFFSETS order).
_PARITY = (1 << (2 * KEY_BITS)) | (1 << KEY_BITS) | 1
_GATHER = (1 << (63 - 2 * KEY_BITS)) | (1 << (62 - KEY_BITS)) | (1 << 61)


def cell_and_octant(packed_dense: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Packed dense keys (N,) int64 -> (pack(2 * (key >> 1)) (N,), octant index (N,) in [0, 8))."""
    return packed_dense & ~_PARITY, (((packed_dense & _PARITY) * _GATHER) >> 61) & 7


def unpack_keys(packed: torch.Tensor) -> torch.Tensor:
    """Inverse of ``pack_keys``. packed: (N,) int64 (>= 0). Returns (N, 3) int64 keys."""
    if packed.dim() != 1 or packed.dtype != torch.int64:
        raise ValueError(
            f"unpack_keys: expected (N,) int64, got shape {tuple(packed.shape)} dtype {packed.dtype}"
        )
    if packed.numel() and bool((packed < 0).any()):
        raise ValueError("unpack_keys: packed keys are non-negative; got a negative value")
    x = (packed >> (2 * KEY_BITS)) & _MASK
    y = (packed >> KEY_BITS) & _MASK
    z = packed & _MASK
    return torch.stack([x, y, z], dim=1) - KEY_BIAS


def point_keys(points: torch.Tensor, cell: float) -> torch.Tensor:
    """Lattice cell of each point: ``floor(p / cell)``.

    points: (N, 3) float world metres; cell: edge length in metres (> 0).
    Returns (N, 3) int64 keys (floor, so -0.01 m lies in cell -1). Raises ValueError on non-finite points.
    The division happens in the points' dtype; where nested levels must agree exactly, derive the
    coarse key from the fine one (``fine >> 1``) instead of dividing twice (``HashMV.point_voxel_keys``).
    """
    if points.dim() != 2 or points.shape[1] != 3 or not points.is_floating_point():
        raise ValueError(
            f"point_keys: expected (N, 3) float points, got shape {tuple(points.shape)} "
            f"dtype {points.dtype}"
        )
    if not cell > 0:
        raise ValueError(f"point_keys: cell must be > 0 metres, got {cell}")
    q = torch.floor(points / cell)
    # Guard the float -> int64 cast, which is undefined beyond int64 range (and catch NaN / Inf).
    if q.numel() and out_of_range(q, 2.0**62):
        if not bool(torch.isfinite(points).all()):
            raise ValueError("point_keys: points contain NaN or Inf")
        raise ValueError(f"point_keys: points too far from the origin for cell {cell} m")
    return q.to(torch.int64)


def unique_first(values: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Distinct entries of values (N,) int64 in order of first occurrence.

    Returns first (U,) int64, the index of each distinct value's first occurrence, increasing; and
    inverse (N,) int64 in [0, U) with values[first[inverse]] == values. Sorts the batch: O(N log N).
    """
    uniq, inv = torch.unique(values, return_inverse=True)
    n = values.numel()
    first = torch.full((uniq.numel(),), n, dtype=torch.int64, device=values.device)
    first.scatter_reduce_(0, inv, torch.arange(n, device=values.device), reduce="amin")
    order = torch.argsort(first)
    rank = torch.empty_like(order)
    rank[order] = torch.arange(order.numel(), device=values.device)
    return first[order], rank[inv]
