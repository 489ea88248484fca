"""A hash map from int64 keys to int64 rows, looked up and filled a whole tensor at a time.

The fused scene (:mod:`online3d.models.heads.semantic_fusion`) finds each frame's ~15k voxels
among up to millions; a Python ``dict`` did that one key at a time (about 6 ms a frame on this
project's CPU). :class:`KeyIndex` is an open-addressing table (linear probing, load at most
1/2, a multiplicative hash of the key's bits) whose lookups and inserts are a few tensor
operations per probe round, so the cost per frame follows the frame, not the scene; growing
the table (doubling) re-inserts every key once, so its cost per inserted key is constant.
"""

from __future__ import annotations

import torch

_GOLDEN = -7046029254386353131  # 0x9E3779B97F4A7C15 as a signed int64: Fibonacci hashing
_MIN_BITS = 10


class KeyIndex:
    """Unique int64 keys -> int64 rows (non-negative); a missing key reads -1.

    Args:
        capacity: keys the table holds before it first grows (it grows by itself).
    """

    def __init__(self, capacity: int = 1024) -> None:
        bits = max(_MIN_BITS, int(2 * max(capacity, 1) - 1).bit_length())
        self._alloc(bits)
        self._size = 0

    def _alloc(self, bits: int) -> None:
        self._bits = bits
        self._keys = torch.zeros((1 << bits,), dtype=torch.int64)
        self._rows = torch.full((1 << bits,), -1, dtype=torch.int64)  # -1: an empty slot

    def __len__(self) -> int:
        return self._size

    @property
    def capacity(self) -> int:
        """Slots of the table (twice the keys it holds before it grows, at least)."""
        return 1 << self._bits

    def _slots(self, keys: torch.Tensor) -> torch.Tensor:
        # the top bits of key * golden (int64 products wrap): every key bit reaches them
        return ((keys * _GOLDEN) >> (64 - self._bits)) & ((1 << self._bits) - 1)

    @classmethod
    def from_arrays(cls, keys: torch.Tensor, rows: torch.Tensor) -> KeyIndex:
        """An index of ``keys`` ((N,) int64, unique) at ``rows`` ((N,) int64, >= 0)."""
        index = cls(capacity=len(keys))
        index.insert(keys, rows)
        return index

    def copy(self) -> KeyIndex:
        out = KeyIndex.__new__(KeyIndex)
        out._bits, out._size = self._bits, self._size
        out._keys, out._rows = self._keys.clone(), self._rows.clone()
        return out

    def lookup(self, keys: torch.Tensor) -> torch.Tensor:
        """(Q,) int64 row of each of ``keys`` ((Q,) int64, any order, repeats allowed); -1
        where a key is not in the index."""
        keys = keys.reshape(-1).to(torch.int64)
        slot = self._slots(keys)
        row = self._rows[slot]
        hit = self._keys[slot] == keys
        out = torch.where(hit, row, -1)  # an empty slot's row is -1 already
        go_on = (row >= 0) & ~hit  # an occupied slot of another key: probe the next
        if not bool(go_on.any()):
            return out
        pending = go_on.nonzero().squeeze(1)
        qk, slot = keys[pending], slot[pending]
        mask = self.capacity - 1
        while len(pending):
            slot = (slot + 1) & mask
            row = self._rows[slot]
            hit = self._keys[slot] == qk
            out[pending[hit]] = row[hit]
            go_on = (row >= 0) & ~hit
            pending, qk, slot = pending[go_on], qk[go_on], slot[go_on]
        return out

    def insert(self, keys: torch.Tensor, rows: torch.Tensor) -> None:
        """Add ``keys`` ((M,) int64, unique, none of them in the index yet) at ``rows``."""
        keys = keys.reshape(-1).to(torch.int64)
        rows = rows.reshape(-1).to(torch.int64)
        if len(keys) != len(rows):
            raise ValueError(f"KeyIndex.insert: {len(keys)} keys but {len(rows)} rows")
        if len(keys) == 0:
            return
        if bool((rows < 0).any()):
            raise ValueError("KeyIndex.insert: rows must be non-negative")
        if 2 * (self._size + len(keys)) > self.capacity:
            self._grow(self._size + len(keys))
        self._place(keys, rows)
        self._size += len(keys)

    def _grow(self, needed: int) -> None:
        used = self._rows >= 0
        old_keys, old_rows = self._keys[used], self._rows[used]
        self._alloc(max(self._bits + 1, int(2 * needed - 1).bit_length()))
        self._place(old_keys, old_rows)

    def _place(self, keys: torch.Tensor, rows: torch.Tensor) -> None:
        pending = torch.arange(len(keys))
        slot = self._slots(keys)
        mask = self.capacity - 1
        while len(pending):
            free = self._rows[slot] < 0
            # of the keys that reach one free slot, the first (lowest position) takes it
            cand, cslot = pending[free], slot[free]
            uniq, inv = torch.unique(cslot, return_inverse=True)
            first = torch.full((len(uniq),), len(keys), dtype=torch.int64)
            first.scatter_reduce_(0, inv, cand, reduce="amin")
            won = first[inv] == cand
            self._keys[cslot[won]] = keys[cand[won]]
            self._rows[cslot[won]] = rows[cand[won]]
            taken = torch.zeros_like(free)
            taken[free] = won
            pending, slot = pending[~taken], (slot[~taken] + 1) & mask
