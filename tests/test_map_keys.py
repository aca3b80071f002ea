"""Voxel keys: packing, point keys, first-occurrence unique, against plain-Python references."""

import math

import pytest
import torch

from neuv_slam.map.keys import (
    CORNER_OFFSETS,
    KEY_BIAS,
    MAX_ABS_KEY,
    cell_and_octant,
    pack_keys,
    pack_or_absent,
    point_keys,
    unique_first,
    unpack_keys,
)


def ref_pack(x: int, y: int, z: int) -> int:
    return ((x + KEY_BIAS) << 42) | ((y + KEY_BIAS) << 21) | (z + KEY_BIAS)


def test_corner_offsets_order():
    assert CORNER_OFFSETS.dtype == torch.int64 and CORNER_OFFSETS.shape == (8, 3)
    for c in range(8):
        ox, oy, oz = CORNER_OFFSETS[c].tolist()
        assert c == 4 * ox + 2 * oy + oz


def test_pack_matches_reference_and_round_trips():
    g = torch.Generator().manual_seed(0)
    ijk = torch.randint(-MAX_ABS_KEY, MAX_ABS_KEY + 1, (2000, 3), generator=g)
    extremes = torch.tensor(
        [
            [-MAX_ABS_KEY, -MAX_ABS_KEY, -MAX_ABS_KEY],
            [MAX_ABS_KEY, MAX_ABS_KEY, MAX_ABS_KEY],
            [0, 0, 0],
            [-1, -1, -1],
            [-1, 0, 1],
            [MAX_ABS_KEY, -MAX_ABS_KEY, 0],
        ]
    )
    ijk = torch.cat([ijk, extremes])
    packed = pack_keys(ijk)
    assert packed.dtype == torch.int64
    assert bool((packed >= 0).all())
    assert packed.tolist() == [ref_pack(*k) for k in ijk.tolist()]
    assert torch.equal(unpack_keys(packed), ijk)


def test_pack_is_injective_on_neighbours():
    # Neighbouring keys differ in single fields; a carry between fields would merge some of them.
    r = torch.arange(-3, 4)
    ijk = torch.cartesian_prod(r, r, r)
    ijk = torch.cat([ijk, ijk + MAX_ABS_KEY - 3, ijk - MAX_ABS_KEY + 3])
    assert torch.unique(pack_keys(ijk)).numel() == ijk.shape[0]


@pytest.mark.parametrize("bad", [MAX_ABS_KEY + 1, -MAX_ABS_KEY - 1, 2**40])
def test_pack_out_of_range_raises(bad):
    with pytest.raises(ValueError, match="packable range"):
        pack_keys(torch.tensor([[0, 0, 0], [0, bad, 0]]))


def test_pack_rejects_bad_shapes_and_dtypes():
    with pytest.raises(ValueError):
        pack_keys(torch.zeros(4, 2, dtype=torch.int64))
    with pytest.raises(ValueError):
        pack_keys(torch.zeros(4, 3, dtype=torch.int32))
    with pytest.raises(ValueError):
        unpack_keys(torch.tensor([-5]))


def test_point_keys_floor_for_negatives():
    g = torch.Generator().manual_seed(1)
    pts = (torch.rand(500, 3, generator=g, dtype=torch.float64) - 0.5) * 40.0
    special = torch.tensor(
        [[0.0, -0.0, -1e-9], [-0.1, 0.1, -0.05], [1e-9, -0.3, 0.29999]], dtype=torch.float64
    )
    pts = torch.cat([pts, special])
    for cell in (0.1, 0.2, 0.05):
        keys = point_keys(pts, cell)
        ref = [[math.floor(c / cell) for c in p] for p in pts.tolist()]
        assert keys.dtype == torch.int64
        assert keys.tolist() == ref
    assert point_keys(torch.tensor([[-1e-9, -0.0, 0.0]]), 0.1).tolist() == [[-1, 0, 0]]


def test_point_keys_errors():
    with pytest.raises(ValueError, match="NaN"):
        point_keys(torch.tensor([[0.0, float("nan"), 0.0]]), 0.1)
    with pytest.raises(ValueError, match="NaN"):
        point_keys(torch.tensor([[float("inf"), 0.0, 0.0]]), 0.1)
    with pytest.raises(ValueError, match="cell"):
        point_keys(torch.zeros(2, 3), 0.0)
    with pytest.raises(ValueError):
        point_keys(torch.zeros(2, 3, dtype=torch.int64), 0.1)


def test_unique_first_matches_reference():
    g = torch.Generator().manual_seed(2)
    for n in (0, 1, 50, 400):
        values = torch.randint(0, 30, (n,), generator=g)
        first, inverse = unique_first(values)
        seen, ref_first = {}, []
        for i, v in enumerate(values.tolist()):
            if v not in seen:
                seen[v] = len(ref_first)
                ref_first.append(i)
        assert first.tolist() == ref_first
        assert inverse.tolist() == [seen[v] for v in values.tolist()]


def test_cell_and_octant_of_packed_dense_keys():
    g = torch.Generator().manual_seed(3)
    dense = torch.randint(-MAX_ABS_KEY + 1, MAX_ABS_KEY, (3000, 3), generator=g)
    r = torch.arange(-2, 2)
    dense = torch.cat([dense, torch.cartesian_prod(r, r, r), torch.tensor([[MAX_ABS_KEY - 1] * 3])])
    cell, octant = cell_and_octant(pack_keys(dense))
    want_cell, want_octant = [], []
    for x, y, z in dense.tolist():
        want_cell.append(ref_pack(2 * (x // 2), 2 * (y // 2), 2 * (z // 2)))
        want_octant.append(
            4 * (x % 2) + 2 * (y % 2) + z % 2
        )  # Python // and % floor, as the lattice
    assert cell.tolist() == want_cell and octant.tolist() == want_octant


def test_pack_or_absent_marks_unpackable_rows():
    keys = torch.tensor([[1, 2, 3], [MAX_ABS_KEY + 1, 0, 0], [-4, -5, -6], [0, 0, -(2**40)]])
    assert pack_or_absent(keys).tolist() == [ref_pack(1, 2, 3), -1, ref_pack(-4, -5, -6), -1]
    assert pack_or_absent(keys[[0, 2]]).tolist() == pack_keys(keys[[0, 2]]).tolist()


def test_package_exports_import():
    import neuv_slam.map as pkg
    from neuv_slam.map import allocation, hashmv, hashtable, keys, voxel_index

    for module in (pkg, keys, hashtable, hashmv, voxel_index, allocation):
        for name in module.__all__:
            assert getattr(module, name) is not None, f"{module.__name__}.{name}"
