"""Growable int64 storage on a device: a hash table (open addressing, linear probing) and row arrays.

Keys are non-negative int64 (packed voxel keys, see ``keys.py``); ``-1`` marks an empty slot. The capacity is
a power of two and the load factor is kept at or below ``max_load`` (at most 1/2, so expected probe counts
stay ~1.5 for a hit and ~2.5 for a miss); the table doubles and re-inserts everything when an insert would
pass it (amortised O(1) per key). Every operation is vectorised over the batch; the only Python loop is over
probe steps, bounded by the longest probe run. There is no deletion (the map only grows).
"""

from __future__ import annotations

import torch

__all__ = ["EMPTY", "GrowableRows", "TensorHashTable"]

EMPTY = -1
# 2**64 / golden ratio as a signed int64 (Fibonacci hashing): the top bits of key * _FIB, taken modulo
# 2**64, depend on every bit of the key and spread lattice-structured keys evenly.
_FIB = -7046029254386353131


def _check_keys(keys: torch.Tensor, name: str) -> None:
    if keys.dim() != 1 or keys.dtype != torch.int64:
        raise ValueError(
            f"TensorHashTable.{name}: expected (N,) int64 keys, got shape {tuple(keys.shape)} "
            f"dtype {keys.dtype}"
        )


class TensorHashTable:
    """Map from non-negative int64 keys to int64 values, stored as tensors on ``device``.

    initial_capacity: slots to start with (rounded up to a power of two); max_load in (0, 0.5]: lower
    trades memory for shorter probe runs (cheaper lookups, misses especially).
    """

    def __init__(
        self,
        device: torch.device | str = "cpu",
        initial_capacity: int = 1024,
        max_load: float = 0.5,
    ) -> None:
        if initial_capacity < 2:
            raise ValueError(
                f"TensorHashTable: initial_capacity must be >= 2, got {initial_capacity}"
            )
        if not 0 < max_load <= 0.5:
            raise ValueError(f"TensorHashTable: max_load must be in (0, 0.5], got {max_load}")
        self.device = torch.device(device)
        self.max_load = float(max_load)
        self._log2 = max(1, (int(initial_capacity) - 1).bit_length())
        self._keys = torch.full((1 << self._log2,), EMPTY, dtype=torch.int64, device=self.device)
        self._values = torch.full_like(self._keys, EMPTY)
        self._count = 0

    @property
    def capacity(self) -> int:
        return 1 << self._log2

    def __len__(self) -> int:
        return self._count

    def _slots(self, keys: torch.Tensor) -> torch.Tensor:
        return ((keys * _FIB) >> (64 - self._log2)) & (self.capacity - 1)

    def insert(self, keys: torch.Tensor, values: torch.Tensor, check: bool = True) -> None:
        """Insert new keys.

        keys: (N,) int64 >= 0, unique and not yet in the table; values: (N,) int64.
        With ``check`` (default) a negative, repeated or already present key raises ValueError before
        anything is written; callers that have just looked the keys up may pass ``check=False``.
        """
        _check_keys(keys, "insert")
        if values.shape != keys.shape or values.dtype != torch.int64:
            raise ValueError(
                f"TensorHashTable.insert: values must be (N,) int64 like keys {tuple(keys.shape)}, "
                f"got shape {tuple(values.shape)} dtype {values.dtype}"
            )
        n = keys.numel()
        if n == 0:
            return
        keys, values = keys.to(self.device), values.to(self.device)
        if check:
            if bool((keys < 0).any()):
                raise ValueError("TensorHashTable.insert: keys must be >= 0 (-1 marks empty slots)")
            if torch.unique(keys).numel() != n:
                raise ValueError("TensorHashTable.insert: keys within the batch are not unique")
            if bool((self.lookup(keys) != EMPTY).any()):
                raise ValueError("TensorHashTable.insert: some keys are already in the table")
        needed = self._count + n
        if needed > self.max_load * self.capacity:
            log2 = self._log2
            while needed > self.max_load * (1 << log2):
                log2 += 1
            self._rehash(log2)
        self._place(keys, values)
        self._count = needed

    def _rehash(self, log2: int) -> None:
        old_keys, old_values = self.items()
        self._log2 = log2
        self._keys = torch.full((1 << log2,), EMPTY, dtype=torch.int64, device=self.device)
        self._values = torch.full_like(self._keys, EMPTY)
        self._place(old_keys, old_values)

    def _place(self, keys: torch.Tensor, values: torch.Tensor) -> None:
        # Each round every pending key tries its current slot; among keys racing for one empty slot the
        # largest wins (scatter amax is deterministic on every device) and the rest move one slot on.
        mask = self.capacity - 1
        idx = torch.arange(keys.numel(), device=self.device)
        k, pos = keys, self._slots(keys)
        while idx.numel():
            free = torch.nonzero(self._keys.index_select(0, pos) == EMPTY).squeeze(1)
            self._keys.scatter_reduce_(0, pos[free], k[free], reduce="amax")
            won = torch.zeros_like(k, dtype=torch.bool)
            won[free] = self._keys.index_select(0, pos[free]) == k[free]
            w = torch.nonzero(won).squeeze(1)
            self._values.index_copy_(0, pos[w], values.index_select(0, idx[w]))
            rest = torch.nonzero(~won).squeeze(1)
            idx, k = idx.index_select(0, rest), k.index_select(0, rest)
            pos = (pos.index_select(0, rest) + 1) & mask

    def lookup(self, keys: torch.Tensor, default: int = EMPTY) -> torch.Tensor:
        """Values of keys: (N,) int64 -> (N,) int64, ``default`` where the key is absent (or negative)."""
        _check_keys(keys, "lookup")
        keys = keys.to(self.device)
        if self._count == 0 or keys.numel() == 0:
            return torch.full_like(keys, default)
        mask = self.capacity - 1
        # The first probe runs over the whole batch uncompacted (most keys settle there); later rounds
        # carry only the keys still probing (one nonzero + index_select per round is the cheap form).
        # Negative keys stop at the first empty slot and never match (-1 "matches" an empty slot, so
        # hits are slot == key != EMPTY).
        pos = self._slots(keys)
        slot = self._keys.index_select(0, pos)
        occupied = slot != EMPTY
        hit = (slot == keys) & occupied
        out = torch.where(hit, self._values.index_select(0, pos), default)
        idx = torch.nonzero(occupied & ~hit).squeeze(1)
        k, pos = keys.index_select(0, idx), pos.index_select(0, idx)
        while idx.numel():
            pos = (pos + 1) & mask
            slot = self._keys.index_select(0, pos)
            h = torch.nonzero((slot == k) & slot.ne(EMPTY)).squeeze(1)
            out.index_copy_(
                0, idx.index_select(0, h), self._values.index_select(0, pos.index_select(0, h))
            )
            rest = torch.nonzero(slot.ne(k) & slot.ne(EMPTY)).squeeze(1)
            idx, k, pos = (
                idx.index_select(0, rest),
                k.index_select(0, rest),
                pos.index_select(0, rest),
            )
        return out

    def items(self) -> tuple[torch.Tensor, torch.Tensor]:
        """All stored (keys, values) as two (len,) int64 tensors, in slot order."""
        used = torch.nonzero(self._keys != EMPTY).squeeze(1)
        return self._keys.index_select(0, used), self._values.index_select(0, used)

    def memory_bytes(self) -> int:
        return self._keys.numel() * self._keys.element_size() * 2

    def state_dict(self) -> dict:
        """The slot arrays themselves (so loading needs no re-hash), the count and max_load."""
        return {
            "keys": self._keys.clone(),
            "values": self._values.clone(),
            "count": self._count,
            "max_load": self.max_load,
        }

    def load_state_dict(self, d: dict) -> None:
        """Restore a table saved by ``state_dict``; ValueError names a missing or inconsistent entry."""
        for name in ("keys", "values", "count", "max_load"):
            if name not in d:
                raise ValueError(f"TensorHashTable.load_state_dict: missing entry '{name}'")
        keys = d["keys"].to(self.device, torch.int64)
        values = d["values"].to(self.device, torch.int64)
        cap = keys.numel()
        if keys.dim() != 1 or cap < 2 or cap & (cap - 1) or values.shape != keys.shape:
            raise ValueError(
                "TensorHashTable.load_state_dict: 'keys' and 'values' must be equal (C,) tensors "
                f"with C a power of two, got {tuple(keys.shape)} and {tuple(values.shape)}"
            )
        count = int((keys != EMPTY).sum())
        if count != int(d["count"]):
            raise ValueError(
                f"TensorHashTable.load_state_dict: 'count' {d['count']} != {count} occupied slots"
            )
        if not 0 < float(d["max_load"]) <= 0.5 or count > float(d["max_load"]) * cap:
            raise ValueError(
                f"TensorHashTable.load_state_dict: 'max_load' {d['max_load']} invalid for "
                f"{count} keys in {cap} slots"
            )
        self._log2 = cap.bit_length() - 1
        self._keys, self._values, self._count = keys, values, count
        self.max_load = float(d["max_load"])

    @classmethod
    def from_items(
        cls,
        keys: torch.Tensor,
        values: torch.Tensor,
        device: torch.device | str = "cpu",
        max_load: float = 0.5,
    ) -> TensorHashTable:
        """A new table holding keys -> values ((N,) int64 each, keys unique and >= 0)."""
        table = cls(device, max(2, int(keys.numel() / max_load) + 1), max_load)
        table.insert(keys, values)
        return table

    def to(self, device: torch.device | str) -> TensorHashTable:
        """Move the table to ``device`` in place; returns self."""
        self.device = torch.device(device)
        self._keys = self._keys.to(self.device)
        self._values = self._values.to(self.device)
        return self


class GrowableRows:
    """An (n, width) int64 array on a device that grows by capacity doubling (amortised O(1) appends).

    ``data`` is the whole buffer; rows past ``n`` are unused and hold -1.
    """

    def __init__(self, width: int, device: torch.device | str, capacity: int = 1024) -> None:
        self.data = torch.full((max(1, capacity), width), -1, dtype=torch.int64, device=device)
        self.n = 0

    def view(self) -> torch.Tensor:
        """(n, width) used part (a view)."""
        return self.data[: self.n]

    def resize(self, n: int) -> None:
        """Make rows [0, n) usable (n never shrinks)."""
        cap = self.data.shape[0]
        if n > cap:
            while cap < n:
                cap *= 2
            grown = torch.full(
                (cap, self.data.shape[1]), -1, dtype=torch.int64, device=self.data.device
            )
            grown[: self.n] = self.data[: self.n]
            self.data = grown
        self.n = max(self.n, n)

    def append(self, rows: torch.Tensor) -> None:
        """Append rows: (k, width) int64."""
        n0 = self.n
        self.resize(n0 + rows.shape[0])
        self.data[n0 : self.n] = rows

    def to(self, device: torch.device | str) -> GrowableRows:
        """Move the buffer to ``device`` in place; returns self."""
        self.data = self.data.to(device)
        return self
