"""coords_to_keys: batch index above 3 x 18-bit coordinates, validated, invertible."""

from __future__ import annotations

import pytest
import torch

from online3d.sparse.tensor import (
    KEY_BATCH_MAX,
    KEY_COORD_MAX,
    KEY_COORD_MIN,
    coords_to_keys,
    keys_to_coords,
    lookup,
)


def naive_keys(coords: torch.Tensor, batch: torch.Tensor) -> list[int]:
    """Python-int reference: batch * 2^54 + sum over d of (c_d + 2^17) * 2^(18 (2 - d))."""
    out = []
    for (x, y, z), b in zip(coords.tolist(), batch.tolist(), strict=True):
        out.append((((b << 18 | (x + (1 << 17))) << 18 | (y + (1 << 17))) << 18) | (z + (1 << 17)))
    return out


def test_batch_20_packs_uniquely_and_round_trips():
    g = torch.Generator().manual_seed(0)
    n_batch = 20
    coords = torch.randint(-300, 300, (4000, 3), generator=g)
    # the same coordinates in every batch item: keys must still differ across items
    coords = torch.cat([coords, coords[:50]])
    batch = torch.cat([torch.randint(0, n_batch, (4000,), generator=g), torch.arange(50) % 20])
    pairs = {(b, *c) for b, c in zip(batch.tolist(), coords.tolist(), strict=True)}
    keys = coords_to_keys(coords, batch)
    assert keys.dtype == torch.int64 and bool((keys >= 0).all())
    assert len(torch.unique(keys)) == len(pairs)
    assert keys.tolist() == naive_keys(coords, batch)
    back, b = keys_to_coords(keys)
    assert torch.equal(back, coords) and torch.equal(b, batch)
    # sorting keys sorts by batch first
    assert bool((torch.diff(b[torch.argsort(keys)]) >= 0).all())
    # lookup between two batches of the same voxels finds the right item
    rows = lookup(keys[batch == 7], keys[batch == 3])
    assert bool((rows == -1).all())


def test_extreme_values_round_trip_and_stay_ordered():
    coords = torch.tensor(
        [[KEY_COORD_MIN] * 3, [KEY_COORD_MAX] * 3, [0, 0, 0], [KEY_COORD_MIN, 0, KEY_COORD_MAX]]
    )
    batch = torch.tensor([KEY_BATCH_MAX, 0, 511, 16])
    keys = coords_to_keys(coords, batch)
    assert keys.tolist() == naive_keys(coords, batch)
    assert bool((keys >= 0).all())
    back, b = keys_to_coords(keys)
    assert torch.equal(back, coords) and torch.equal(b, batch)
    # without a batch, and with fewer dimensions
    k = coords_to_keys(coords)
    assert torch.equal(keys_to_coords(k)[0], coords)
    assert torch.equal(keys_to_coords(coords_to_keys(coords[:, :2]), dims=2)[0], coords[:, :2])
    assert coords_to_keys(torch.zeros((0, 3), dtype=torch.int64)).shape == (0,)


@pytest.mark.parametrize(
    ("coords", "batch", "match"),
    [
        ([[KEY_COORD_MAX + 1, 0, 0]], None, r"coordinates span \[0, 131072\], outside .*131071"),
        ([[0, KEY_COORD_MIN - 1, 5]], None, r"coordinates span \[-131073, 5\]"),
        ([[0, 0, 0], [1, 1, 1]], [0, 512], r"batch indices span \[0, 512\], outside .*\[0, 511\]"),
        ([[0, 0, 0]], [-1], r"batch indices span \[-1, -1\]"),
    ],
)
def test_out_of_range_raises(coords, batch, match):
    b = None if batch is None else torch.tensor(batch)
    with pytest.raises(ValueError, match=match):
        coords_to_keys(torch.tensor(coords), b)


def test_bad_inputs_are_named():
    with pytest.raises(ValueError, match=r"coords must be \(N, D<=3\)"):
        coords_to_keys(torch.zeros((3, 4), dtype=torch.int64))
    with pytest.raises(ValueError, match="must be integers"):
        coords_to_keys(torch.zeros((3, 3)))
    with pytest.raises(ValueError, match=r"batch must be \(3,\)"):
        coords_to_keys(torch.zeros((3, 3), dtype=torch.int64), torch.zeros(2, dtype=torch.int64))
    # a NaN position floors to int64 min: refused instead of packed
    nan = torch.floor(torch.tensor([[float("nan"), 0.0, 0.0]]) / 0.02).to(torch.int64)
    with pytest.raises(ValueError, match="not finite"):
        coords_to_keys(nan)
