"""TensorHashTable against a Python dict: random batches, growth, colliding keys, errors, persistence."""

import io

import pytest
import torch

from neuv_slam.map.hashtable import EMPTY, GrowableRows, TensorHashTable


def check_against(table: TensorHashTable, ref: dict, queries: torch.Tensor) -> None:
    got = table.lookup(queries).tolist()
    assert got == [ref.get(k, -1) for k in queries.tolist()]


@pytest.mark.parametrize("max_load", [0.5, 0.25])
def test_random_batches_with_growth_match_dict(max_load):
    g = torch.Generator().manual_seed(0)
    table = TensorHashTable("cpu", initial_capacity=2, max_load=max_load)
    ref: dict[int, int] = {}
    universe = torch.randint(0, 2**62, (6000,), generator=g).unique()
    universe = universe[torch.randperm(universe.numel(), generator=g)]
    start = 0
    for size in (1, 3, 17, 200, 5, 900, 2000, 64):
        keys = universe[start : start + size]
        start += size
        values = torch.randint(-(2**40), 2**40, (keys.numel(),), generator=g)
        table.insert(keys, values)
        ref.update(zip(keys.tolist(), values.tolist(), strict=True))
        assert len(table) == len(ref)
        cap = table.capacity
        assert cap & (cap - 1) == 0 and len(table) <= max_load * cap
        absent = torch.randint(0, 2**62, (300,), generator=g)
        queries = torch.cat([universe[: start + 50], absent, torch.tensor([0, EMPTY, -7])])
        check_against(table, ref, queries)
    keys, values = table.items()
    assert dict(zip(keys.tolist(), values.tolist(), strict=True)) == ref


def _keys_with_home(table: TensorHashTable, home: int, count: int, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    found = []
    while sum(k.numel() for k in found) < count:
        cand = torch.randint(0, 2**62, (200000,), generator=g)
        found.append(cand[table._slots(cand) == home])
    return torch.cat(found).unique()[:count]


def test_colliding_keys_and_wrap_around():
    table = TensorHashTable("cpu", initial_capacity=256)
    cap = table.capacity
    last = _keys_with_home(table, cap - 1, 40, seed=1)  # runs wrap past the end of the array
    mid = _keys_with_home(table, 17, 40, seed=2)
    assert last.numel() == 40 and mid.numel() == 40
    ref: dict[int, int] = {}
    for i, batch in enumerate((last[:25], mid, last[25:])):
        values = torch.arange(batch.numel()) + 1000 * i
        table.insert(batch, values)
        ref.update(zip(batch.tolist(), values.tolist(), strict=True))
    assert table.capacity == cap  # 80 keys in 256 slots: no growth, so the runs really collide
    others = _keys_with_home(table, 0, 10, seed=3)
    check_against(table, ref, torch.cat([last, mid, others]))
    # the run homed at the last slot continues at slot 0 and then merges with the run homed at 17
    assert bool((table._keys[:10] != EMPTY).all())


def test_lattice_keys_hash_evenly():
    from neuv_slam.map.keys import pack_keys

    r = torch.arange(-16, 16)
    keys = pack_keys(torch.cartesian_prod(r, r, r))
    table = TensorHashTable("cpu", initial_capacity=2)
    table.insert(keys, torch.arange(keys.numel()))
    stored, _ = table.items()
    home = table._slots(stored)
    slot = torch.nonzero(table._keys != EMPTY).squeeze(1)
    displacement = (slot - home) & (table.capacity - 1)
    # linear probing at load <= 1/2 with a good hash displaces a key by ~0.5 slots on average
    assert displacement.float().mean() < 1.0
    assert torch.equal(table.lookup(keys), torch.arange(keys.numel()))


def test_insert_errors_leave_table_unchanged():
    table = TensorHashTable("cpu", initial_capacity=8)
    table.insert(torch.tensor([5, 9]), torch.tensor([50, 90]))
    for keys in (torch.tensor([1, 1]), torch.tensor([2, 9]), torch.tensor([-3])):
        with pytest.raises(ValueError):
            table.insert(keys, torch.zeros_like(keys))
        assert len(table) == 2
        assert table.lookup(torch.tensor([1, 2, 5, 9])).tolist() == [-1, -1, 50, 90]
    with pytest.raises(ValueError):
        table.insert(torch.tensor([3]), torch.tensor([1, 2]))
    with pytest.raises(ValueError):
        table.lookup(torch.tensor([[3]]))
    with pytest.raises(ValueError):
        TensorHashTable("cpu", max_load=0.75)


def test_empty_table_and_empty_batches():
    table = TensorHashTable("cpu")
    assert table.lookup(torch.tensor([0, 4, EMPTY])).tolist() == [-1, -1, -1]
    table.insert(torch.empty(0, dtype=torch.int64), torch.empty(0, dtype=torch.int64))
    assert len(table) == 0
    assert table.lookup(torch.empty(0, dtype=torch.int64)).numel() == 0


def test_state_dict_round_trip_and_from_items():
    g = torch.Generator().manual_seed(4)
    keys = torch.randint(0, 2**62, (700,), generator=g).unique()
    values = torch.randint(0, 100, (keys.numel(),), generator=g)
    table = TensorHashTable.from_items(keys, values)
    assert len(table) == keys.numel() and len(table) <= 0.5 * table.capacity
    buf = io.BytesIO()
    torch.save(table.state_dict(), buf)
    buf.seek(0)
    loaded = TensorHashTable("cpu")
    loaded.load_state_dict(torch.load(buf))
    queries = torch.cat([keys, torch.randint(0, 2**62, (100,), generator=g)])
    assert torch.equal(loaded.lookup(queries), table.lookup(queries))
    more = torch.tensor([3, 11])
    loaded.insert(more, torch.tensor([1, 2]))
    assert loaded.lookup(more).tolist() == [1, 2]
    bad = table.state_dict()
    bad["count"] += 1
    with pytest.raises(ValueError, match="count"):
        TensorHashTable("cpu").load_state_dict(bad)
    with pytest.raises(ValueError, match="missing"):
        TensorHashTable("cpu").load_state_dict({"keys": bad["keys"]})


def test_lookup_default_for_absent_and_negative_keys():
    g = torch.Generator().manual_seed(5)
    table = TensorHashTable("cpu", initial_capacity=16)
    keys = torch.randint(0, 2**62, (7,), generator=g).unique()
    table.insert(keys, torch.arange(keys.numel()) + 10)
    queries = torch.cat([keys, torch.tensor([EMPTY, -12345, 3])])
    got = table.lookup(queries, default=0).tolist()
    assert got == [*range(10, 10 + keys.numel()), 0, 0, 0]


def test_growable_rows_keep_rows_across_doubling():
    rows = GrowableRows(3, "cpu", capacity=1)
    ref: list[list[int]] = []
    g = torch.Generator().manual_seed(6)
    for size in (0, 1, 2, 5, 40, 3):
        block = torch.randint(-100, 100, (size, 3), generator=g)
        rows.append(block)
        ref.extend(block.tolist())
        assert rows.view().tolist() == ref and rows.data.shape[0] >= rows.n
    rows.resize(rows.n + 4)  # new rows read -1 until written
    assert rows.view()[-4:].tolist() == [[-1, -1, -1]] * 4
