"""KeyIndex (online3d.sparse.key_index) against a Python dict."""

from __future__ import annotations

import pytest
import torch

from online3d.sparse.key_index import KeyIndex


def _reference(d: dict[int, int], q: torch.Tensor) -> torch.Tensor:
    return torch.tensor([d.get(k, -1) for k in q.tolist()], dtype=torch.int64)


@pytest.mark.parametrize("seed", [0, 1])
def test_lookup_matches_a_dict_through_growth(seed: int) -> None:
    g = torch.Generator().manual_seed(seed)
    # wide random keys, negative ones, and a dense block of neighbours (packed voxel keys)
    keys = torch.cat([torch.randint(-(2**62), 2**62, (20000,), generator=g),
                      torch.arange(-500, 500), torch.arange(2**40, 2**40 + 3000)])  # fmt: skip
    keys = torch.unique(keys)
    keys = keys[torch.randperm(len(keys), generator=g)]
    index, ref = KeyIndex(capacity=16), {}
    for a in range(0, len(keys), 1700):  # many inserts, the table doubling several times
        k = keys[a : a + 1700]
        rows = torch.randint(0, 10**9, (len(k),), generator=g)
        index.insert(k, rows)
        ref.update(zip(k.tolist(), rows.tolist(), strict=True))
        assert len(index) == len(ref) and index.capacity >= 2 * len(ref)
    missing = torch.randint(-(2**62), 2**62, (3000,), generator=g)
    q = torch.cat([keys, keys[:500], missing, torch.tensor([0, -1])])
    q = q[torch.randperm(len(q), generator=g)]
    assert torch.equal(index.lookup(q), _reference(ref, q))
    assert torch.equal(index.lookup(torch.zeros((0,), dtype=torch.int64)),
                       torch.zeros((0,), dtype=torch.int64))  # fmt: skip


def test_from_arrays_copy_and_insertion_order() -> None:
    keys = torch.arange(0, 50000, 7) * 1_000_003
    rows = torch.arange(len(keys))
    a = KeyIndex.from_arrays(keys, rows)
    perm = torch.randperm(len(keys), generator=torch.Generator().manual_seed(3))
    b = KeyIndex.from_arrays(keys[perm], rows[perm])
    q = torch.cat([keys, keys + 1])
    assert torch.equal(a.lookup(q), b.lookup(q))
    assert torch.equal(a.lookup(keys), rows)
    c = a.copy()
    c.insert(torch.tensor([5]), torch.tensor([99]))
    assert a.lookup(torch.tensor([5])).item() == -1 and c.lookup(torch.tensor([5])).item() == 99
    assert len(a) == len(keys) and len(c) == len(keys) + 1


def test_insert_checks_its_arguments() -> None:
    index = KeyIndex()
    with pytest.raises(ValueError, match="3 keys but 2 rows"):
        index.insert(torch.tensor([1, 2, 3]), torch.tensor([0, 1]))
    with pytest.raises(ValueError, match="non-negative"):
        index.insert(torch.tensor([1]), torch.tensor([-1]))
    assert len(index) == 0 and index.lookup(torch.tensor([1])).item() == -1
