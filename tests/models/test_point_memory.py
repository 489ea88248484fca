"""Point voxel memory: merge (max + newest timestamp), dequeue bound, neighbour query."""

from __future__ import annotations

import pytest
import torch

from online3d.models.adapters.memory import PointMemory


def naive_merge(state: dict, coords: torch.Tensor, feats: torch.Tensor, t: int) -> None:
    for c, f in zip(coords.tolist(), feats, strict=True):
        key = tuple(c)
        if key in state:
            old_f, _ = state[key]
            state[key] = (torch.maximum(old_f, f), t)
        else:
            state[key] = (f.clone(), t)


def as_dict(mem: PointMemory) -> dict:
    return {
        tuple(c): (f, int(ts))
        for c, f, ts in zip(mem.coords.tolist(), mem.features, mem.timestamps, strict=True)
    }


def random_frame(g: torch.Generator, n: int = 60, span: int = 6, batch: int = 2):
    c = torch.randint(-span, span, (n, 3), generator=g)
    b = torch.randint(0, batch, (n, 1), generator=g)
    coords = torch.unique(torch.cat([b, c], 1), dim=0)
    return coords, torch.randn(len(coords), 5, generator=g)


def test_merge_matches_naive_reference():
    g = torch.Generator().manual_seed(0)
    mem = PointMemory(5, max_voxels=10_000)
    ref: dict = {}
    for t in range(6):
        coords, feats = random_frame(g)
        rows = mem.merge(coords, feats, t)
        naive_merge(ref, coords, feats, t)
        # returned rows point at the merged voxels of this frame
        assert torch.equal(mem.coords[rows], coords)
    got = as_dict(mem)
    assert got.keys() == ref.keys()
    for k, (f, ts) in ref.items():
        assert torch.equal(got[k][0], f) and got[k][1] == ts


def test_merge_keeps_gradients():
    mem = PointMemory(2, max_voxels=100)
    a = torch.tensor([[1.0, -2.0]], requires_grad=True)
    b = torch.tensor([[0.5, 3.0]], requires_grad=True)
    c = torch.tensor([[0, 1, 1, 1]])
    mem.merge(c, a, 0)
    mem.merge(c, b, 1)
    mem.features.sum().backward()
    assert a.grad.tolist() == [[1.0, 0.0]] and b.grad.tolist() == [[0.0, 1.0]]


def test_dequeue_drops_old_voxels_and_bounds_size():
    mem = PointMemory(1, max_voxels=50, queue_length=3)
    dequeued = 0
    for t in range(40):
        before = len(mem)
        coords = torch.tensor([[0, t * 10 + i, 0, 0] for i in range(10)])
        mem.merge(coords, torch.full((10, 1), float(t)), t)
        assert len(mem) <= 50
        if before + 10 > 50:  # over the bound: exactly the voxels of the last l=3 frames stay
            dequeued += 1
            assert sorted(set(mem.timestamps.tolist())) == [t - 2, t - 1, t]
            assert len(mem) == 30
        else:  # under the bound nothing is dropped
            assert len(mem) == before + 10
    assert dequeued > 0
    # hard bound even when one frame is larger than the memory
    big = torch.stack([torch.zeros(80), torch.arange(80), torch.zeros(80), torch.zeros(80)], 1)
    mem.merge(big.long(), torch.zeros(80, 1), 41)
    assert len(mem) == 50


@pytest.mark.parametrize("scale", [1.0, 1.5, 2.5, 3.0, 4.0])
@pytest.mark.parametrize("seed", [3, 4])
def test_neighbour_query_is_the_enlarged_box_per_batch(scale, seed):
    """Integer box bounds (the query's implementation) against the definition in floats:
    voxel centres within the enlarged box; the box edges fall on voxel centres for some
    scales and frames, which the integer bounds must keep."""
    g = torch.Generator().manual_seed(seed)
    mem = PointMemory(5, max_voxels=10_000)
    coords, feats = random_frame(g, n=400, span=12)
    mem.merge(coords, feats, 0)
    if seed == 3:
        cur = torch.tensor([[0, 0, 0, 0], [0, 1, 2, 0], [1, -3, -3, -3], [1, -2, -3, -3]])
    else:
        cur = random_frame(g, n=6, span=4)[0]
    got = set(mem.neighbours(cur, scale).tolist())

    def expected(cur: torch.Tensor) -> set:
        out = set()
        for b in torch.unique(cur[:, 0]).tolist():
            c = cur[cur[:, 0] == b, 1:].double()
            lo, hi = c.min(0).values, c.max(0).values + 1
            centre, half = (lo + hi) / 2, (hi - lo) / 2 * scale
            for i, row in enumerate(mem.coords.tolist()):
                if row[0] == b and all(abs(row[1 + d] + 0.5 - centre[d]) <= half[d]
                                       for d in range(3)):  # fmt: skip
                    out.add(i)
        return out

    assert got == expected(cur) and len(got) > 0
    one = cur[cur[:, 0] == cur[0, 0]]  # a single stream's frame (the inference path)
    assert set(mem.neighbours(one, scale).tolist()) == expected(one)


def test_state_dict_round_trip_and_reset():
    g = torch.Generator().manual_seed(1)
    mem = PointMemory(5, max_voxels=1000)
    for t in range(3):
        mem.merge(*random_frame(g), t)
    other = PointMemory(5, max_voxels=1000)
    other.load_state_dict(mem.state_dict())
    coords, feats = random_frame(g)
    mem.merge(coords, feats, 3)
    other.merge(coords, feats, 3)
    assert as_dict(mem).keys() == as_dict(other).keys()
    assert torch.equal(mem.features, other.features)
    mem.reset()
    assert len(mem) == 0
