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


@pytest.mark.parametrize("rule", ["max", "replace"])
def test_inference_shares_the_coordinate_plan_between_memories_of_one_stream(rule):
    """Two memories fed the same voxels (the segmenter's and the detector's level) share one
    merge plan in inference: the second reuses the first's coordinates (the same tensors) and
    neighbour rows, and both end exactly where the uncached path (autograd on) ends, through
    the dequeue and its hard bound; a memory with another history plans for itself (until the
    dequeue has made its voxels the same)."""
    g = torch.Generator().manual_seed(7)
    first, second, other = (PointMemory(5, max_voxels=150, queue_length=3, merge_rule=rule)
                            for _ in range(3))  # fmt: skip
    refs = [PointMemory(5, max_voxels=150, queue_length=3, merge_rule=rule) for _ in range(3)]
    other.merge(*random_frame(g, n=40, span=5, batch=1), 0)
    refs[2].merge(other.coords.clone(), other.features.clone(), 0)
    for t in range(1, 9):
        coords, f1 = random_frame(g, n=90, span=6, batch=1)
        f2, f3 = torch.randn(len(coords), 5, generator=g), torch.randn(len(coords), 5, generator=g)
        with torch.no_grad():
            rows = [m.merge(coords, f, t) for m, f in zip((first, second, other), (f1, f2, f3),
                                                            strict=True)]  # fmt: skip
            nbs = [m.neighbours(coords, 2.5) for m in (first, second, other)]
        ref_rows = [m.merge(coords, f, t) for m, f in zip(refs, (f1, f2, f3), strict=True)]
        ref_nbs = [m.neighbours(coords, 2.5) for m in refs]
        assert second.coords is first.coords and nbs[1] is nbs[0]
        if t == 1:  # later its extra voxels age out and it joins the others' plan
            assert other.coords is not first.coords
        for m, r, rr, nb, rnb, ref in zip((first, second, other), rows, ref_rows, nbs, ref_nbs,
                                          refs, strict=True):  # fmt: skip
            assert torch.equal(m.coords, ref.coords) and torch.equal(m.timestamps, ref.timestamps)
            assert torch.equal(m.features, ref.features)
            assert torch.equal(r, rr) and torch.equal(nb, rnb)
    assert len(first) == 150  # the hard bound was reached
    assert not torch.equal(first.features, second.features)


def test_inference_plans_differ_for_the_same_voxels_with_other_timestamps():
    g = torch.Generator().manual_seed(8)
    a, fa = random_frame(g, n=80, span=5, batch=1)
    part = a[: len(a) // 2]
    rest = a[len(a) // 2 :]
    frame, ff = random_frame(g, n=60, span=5, batch=1)
    ends = []
    for later in (part, rest):  # the same voxels, touched last at different steps
        with torch.no_grad():
            m = PointMemory(5, max_voxels=10_000)
            m.merge(a, fa, 0)
            m.merge(later, torch.zeros(len(later), 5), 1)
            m.merge(frame, ff, 2)
        ref = PointMemory(5, max_voxels=10_000)
        ref.merge(a, fa, 0)
        ref.merge(later, torch.zeros(len(later), 5), 1)
        ref.merge(frame, ff, 2)
        assert torch.equal(m.timestamps, ref.timestamps) and torch.equal(m.coords, ref.coords)
        ends.append(m.timestamps)
    assert not torch.equal(ends[0], ends[1])
