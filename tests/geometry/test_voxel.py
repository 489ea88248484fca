"""Voxelisation against a naive dict-of-lists reference, forward and backward."""

from __future__ import annotations

import math
import time

import pytest
import torch

from online3d.geometry.voxel import voxel_coords, voxelize, voxelize_points


def naive_voxelize(coords: torch.Tensor, feats: torch.Tensor, reduce: str):
    """Pure-Python reference: group rows by coordinate tuple, sort keys, reduce lists."""
    groups: dict[tuple[int, ...], list[list[float]]] = {}
    for row, f in zip(coords.tolist(), feats.tolist(), strict=True):
        groups.setdefault(tuple(row), []).append(f)
    keys = sorted(groups)
    pooled = []
    for k in keys:
        rows = groups[k]
        cols = list(zip(*rows, strict=True))
        if reduce == "mean":
            pooled.append([sum(c) / len(c) for c in cols])
        else:
            pooled.append([max(c) for c in cols])
    inverse = [keys.index(tuple(r)) for r in coords.tolist()]
    return keys, pooled, inverse


def test_voxel_coords_floor_by_hand():
    pts = torch.tensor([[0.0, 0.019, -0.001], [0.04, -0.02, 0.0199], [-0.05, 1.0, 0.5]])
    got = voxel_coords(pts, 0.02)
    assert got.dtype == torch.int32 and got.is_contiguous()
    assert got.tolist() == [[0, 0, -1], [2, -1, 0], [-3, 50, 25]]
    origin = torch.tensor([-0.05, 0.0, 0.5])
    assert voxel_coords(pts, 0.02, origin)[2].tolist() == [0, 50, 0]


def test_voxel_coords_against_python_floor():
    g = torch.Generator().manual_seed(1)
    pts = torch.randn(500, 3, generator=g, dtype=torch.float64) * 3
    got = voxel_coords(pts, 0.1).tolist()
    ref = [[math.floor(v / 0.1) for v in p] for p in pts.tolist()]
    assert got == ref


@pytest.mark.parametrize("reduce", ["mean", "max"])
@pytest.mark.parametrize("dims", [3, 4])
def test_voxelize_matches_naive(reduce, dims):
    g = torch.Generator().manual_seed(dims)
    coords = torch.randint(-3, 3, (400, dims), generator=g)
    feats = torch.randn(400, 5, generator=g, dtype=torch.float64)
    uc, pooled, inv = voxelize(coords, feats, reduce)
    keys, ref_pooled, ref_inv = naive_voxelize(coords, feats, reduce)
    assert uc.dtype == torch.int32 and uc.is_contiguous()
    assert [tuple(r) for r in uc.tolist()] == keys
    assert inv.dtype == torch.int64 and inv.tolist() == ref_inv
    torch.testing.assert_close(pooled, torch.tensor(ref_pooled, dtype=torch.float64))
    assert torch.equal(uc[inv].long(), coords.long())
    # Same unique rows as torch.unique(dim=0).
    assert torch.equal(uc.long(), torch.unique(coords, dim=0))


def test_voxelize_wide_coordinate_range_falls_back_to_unique_dim():
    # Ranges whose mixed-radix key would overflow int64 take the unique(dim=0) path.
    coords = torch.tensor(
        [[2**30, -(2**30), 5, 0], [-(2**30), 2**30, 5, 0], [2**30, -(2**30), 5, 0]],
        dtype=torch.int64,
    )
    feats = torch.tensor([[1.0], [2.0], [3.0]])
    uc, pooled, inv = voxelize(coords, feats, "mean")
    assert uc.tolist() == [[-(2**30), 2**30, 5, 0], [2**30, -(2**30), 5, 0]]
    assert pooled.flatten().tolist() == [2.0, 2.0]
    assert inv.tolist() == [1, 0, 1]


def test_max_with_negative_features():
    coords = torch.tensor([[0, 0, 0], [0, 0, 0], [1, 0, 0]], dtype=torch.int32)
    feats = torch.tensor([[-5.0, -1.0], [-2.0, -7.0], [-3.0, -4.0]])
    _, pooled, _ = voxelize(coords, feats, "max")
    assert pooled.tolist() == [[-2.0, -1.0], [-3.0, -4.0]]


@pytest.mark.parametrize("reduce", ["mean", "max"])
def test_gradcheck(reduce):
    g = torch.Generator().manual_seed(7)
    coords = torch.randint(0, 3, (12, 3), generator=g)
    feats = torch.randn(12, 3, generator=g, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda f: voxelize(coords, f, reduce)[1], (feats,))


@pytest.mark.parametrize("reduce", ["mean", "max"])
def test_backward_matches_naive_gradient(reduce):
    # d(sum(w * pooled))/d(features) by hand: mean -> w[v] / count[v]; max -> w[v] at argmax.
    g = torch.Generator().manual_seed(3)
    coords = torch.randint(0, 2, (30, 3), generator=g)
    feats = torch.randn(30, 2, generator=g, dtype=torch.float64, requires_grad=True)
    _, pooled, inv = voxelize(coords, feats, reduce)
    w = torch.randn(pooled.shape, generator=g, dtype=torch.float64)
    (pooled * w).sum().backward()
    keys, ref_pooled, ref_inv = naive_voxelize(coords, feats.detach(), reduce)
    counts = [ref_inv.count(v) for v in range(len(keys))]
    expected = torch.zeros(30, 2, dtype=torch.float64)
    for i, v in enumerate(ref_inv):
        for c in range(2):
            if reduce == "mean":
                expected[i, c] = w[v, c] / counts[v]
            elif feats[i, c].item() == ref_pooled[v][c]:
                expected[i, c] = w[v, c]
    torch.testing.assert_close(feats.grad, expected)


def test_batch_column_keeps_batches_apart():
    pts = torch.tensor([[0.01, 0.01, 0.01], [0.015, 0.011, 0.012], [0.01, 0.01, 0.01]])
    batch = torch.tensor([0, 1, 1])
    uc, pooled, inv = voxelize_points(pts, 0.02, batch=batch)
    assert uc.tolist() == [[0, 0, 0, 0], [1, 0, 0, 0]]
    assert inv.tolist() == [0, 1, 1]
    torch.testing.assert_close(pooled[0], pts[0])
    torch.testing.assert_close(pooled[1], (pts[1] + pts[2]) / 2)
    # Without the batch column all three share one voxel.
    uc2, _, inv2 = voxelize_points(pts, 0.02)
    assert uc2.tolist() == [[0, 0, 0]] and inv2.tolist() == [0, 0, 0]


def test_voxelize_points_centroid_and_features():
    g = torch.Generator().manual_seed(5)
    pts = torch.rand(300, 3, generator=g, dtype=torch.float64)
    feats = torch.randn(300, 4, generator=g, dtype=torch.float64)
    uc, centroid, inv = voxelize_points(pts, 0.25)
    keys, ref, ref_inv = naive_voxelize(voxel_coords(pts, 0.25), pts, "mean")
    assert [tuple(r) for r in uc.tolist()] == keys and inv.tolist() == ref_inv
    torch.testing.assert_close(centroid, torch.tensor(ref, dtype=torch.float64))
    _, mx, _ = voxelize_points(pts, 0.25, feats, reduce="max")
    _, ref_mx, _ = naive_voxelize(voxel_coords(pts, 0.25), feats, "max")
    torch.testing.assert_close(mx, torch.tensor(ref_mx, dtype=torch.float64))


def test_empty_input_and_errors():
    uc, pooled, inv = voxelize(torch.empty((0, 4), dtype=torch.int32), torch.empty((0, 8)))
    assert uc.shape == (0, 4) and pooled.shape == (0, 8) and inv.shape == (0,)
    with pytest.raises(TypeError, match="integer"):
        voxelize(torch.zeros(3, 3), torch.zeros(3, 2))
    with pytest.raises(ValueError, match="reduce"):
        voxelize(torch.zeros(3, 3, dtype=torch.int32), torch.zeros(3, 2), "sum")
    with pytest.raises(ValueError, match="rows"):
        voxelize(torch.zeros(3, 3, dtype=torch.int32), torch.zeros(4, 2))
    with pytest.raises(ValueError, match="voxel_size"):
        voxel_coords(torch.zeros(2, 3), 0.0)
    with pytest.raises(ValueError, match="non-finite"):
        voxel_coords(torch.tensor([[float("nan"), 0.0, 0.0]]), 0.02)


def test_timing_100k_points():
    """~100k points, 32 channels, 2 cm voxels: a few ms per call (measured ~7-14 ms on the
    shared 2-core CPU). The bound is loose so that a loaded machine does not fail it."""
    g = torch.Generator().manual_seed(0)
    pts = torch.rand(100_000, 3, generator=g) * torch.tensor([5.0, 5.0, 2.5])
    feats = torch.randn(100_000, 32, generator=g)
    voxelize_points(pts, 0.02, feats)
    best = float("inf")
    for _ in range(3):
        t0 = time.perf_counter()
        uc, pooled, _ = voxelize_points(pts, 0.02, feats, reduce="mean")
        best = min(best, time.perf_counter() - t0)
    assert pooled.shape == (uc.shape[0], 32)
    print(f"voxelize_points 100k x 32 mean: {best * 1e3:.1f} ms, {uc.shape[0]} voxels")
    assert best < 1.0
