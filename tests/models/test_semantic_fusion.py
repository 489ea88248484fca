"""SemanticFusion against a naive per-voxel dictionary, its snapshots, two-phase update and cap."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from online3d.models.heads.semantic_fusion import CHUNK_ROWS, SemanticFusion

C = 5
VOX = 0.1


def _frames(seed: int, n: int = 6, points: int = 1500):
    g = torch.Generator().manual_seed(seed)
    out = []
    for i in range(n):
        centre = torch.tensor([0.7 * i, 0.0, 0.0])  # frames overlap their neighbours
        p = centre + torch.rand((points, 3), generator=g) * torch.tensor([1.5, 1.5, 1.0])
        s = torch.rand((points, C), generator=g).softmax(1)
        col = torch.rand((points, 3), generator=g)
        out.append((p, s, col))
    return out


def _naive(frames) -> dict[tuple[int, int, int], tuple[np.ndarray, np.ndarray, int]]:
    """voxel -> (max scores, sum of xyz+rgb, count), one point at a time."""
    ref: dict = {}
    for p, s, col in frames:
        for pt, sc, c in zip(p.numpy(), s.numpy(), col.numpy(), strict=True):
            v = tuple(np.floor(pt / np.float32(VOX)).astype(np.int64))
            row = np.concatenate([pt, c]).astype(np.float64)
            if v in ref:
                m, total, n = ref[v]
                ref[v] = (np.maximum(m, sc), total + row, n + 1)
            else:
                ref[v] = (sc.copy(), row, 1)
    return ref


def _as_dict(f: SemanticFusion) -> dict:
    pts, scores = f.points().numpy(), f.scores.numpy()
    keys = f.keys
    assert len(torch.unique(keys)) == len(keys) == len(f)
    out = {}
    for k, p, s in zip(keys.tolist(), pts, scores, strict=True):
        out[k] = (p, s)
    return out


def test_fusion_equals_the_naive_reference_across_chunks():
    frames = _frames(0)
    f = SemanticFusion(C, VOX)
    for fr in frames:
        f.update(*fr)
    assert len(f) > 2 * CHUNK_ROWS  # several chunks, partial ones refilled
    ref = _naive(frames)
    assert len(f) == len(ref)
    pts = torch.tensor(np.array([v[1][:3] / v[2] for v in ref.values()]), dtype=torch.float32)
    rows = f.rows_of(f.voxel_keys(pts))
    assert (rows >= 0).all() and len(torch.unique(rows)) == len(ref)
    scores, fpts = f.scores.numpy(), f.points().numpy()
    for r, (m, total, n) in zip(rows.tolist(), ref.values(), strict=True):
        np.testing.assert_array_equal(scores[r], m)
        np.testing.assert_allclose(fpts[r], total[:3] / n, atol=1e-6)
    labels = f.labels_at(pts)
    np.testing.assert_array_equal(labels.numpy(), scores[rows.numpy()].argmax(1))
    assert f.labels_at(torch.tensor([[100.0, 100.0, 100.0]])).item() == -1


def test_snapshots_never_change_and_prepare_changes_nothing():
    frames = _frames(1)
    f = SemanticFusion(C, VOX)
    f.update(*frames[0])
    f.update(*frames[1])
    snap = f.snapshot()
    kept = (snap.scores.clone(), snap.sums.clone(), snap.keys.clone())
    snap2 = f.snapshot()  # arrays not read before the next updates
    state = f.state_dict()
    upd = f.prepare(*frames[2])
    for a, b in zip(f.state_dict().values(), state.values(), strict=True):
        assert torch.equal(a, b) if isinstance(a, torch.Tensor) else a == b  # nothing changed
    f.commit(upd)
    for fr in frames[3:]:
        f.update(*fr)
    assert torch.equal(snap.scores, kept[0]) and torch.equal(snap.sums, kept[1])
    assert torch.equal(snap2.scores, kept[0]) and torch.equal(snap2.keys, kept[2])
    assert len(f) > snap.rows
    stale = f.prepare(*frames[0])
    f.update(*frames[1])
    with pytest.raises(RuntimeError, match="changed since prepare"):
        f.commit(stale)


def test_state_dict_round_trip_continues_identically():
    frames = _frames(2)
    a = SemanticFusion(C, VOX)
    for fr in frames[:3]:
        a.update(*fr)
    b = SemanticFusion(C, VOX)
    b.load_state_dict(a.state_dict())
    for fr in frames[3:]:
        a.update(*fr)
        b.update(*fr)
    for x, y in zip(a.state_dict().values(), b.state_dict().values(), strict=True):
        assert torch.equal(x, y) if isinstance(x, torch.Tensor) else x == y
    old = a.state_dict()
    del old["key_layout"]  # a state saved before the key packing changed
    with pytest.raises(ValueError, match="packed"):
        b.load_state_dict(old)
    bad = a.state_dict()
    bad["keys"] = torch.cat([bad["keys"][:1], bad["keys"][:-1]])
    with pytest.raises(ValueError, match="duplicate"):
        b.load_state_dict(bad)


def test_voxel_cap_drops_the_farthest_from_the_camera():
    frames = _frames(3, n=8)
    cap = 3000
    f = SemanticFusion(C, VOX, max_voxels=cap)
    for i, (p, s, col) in enumerate(frames):
        cam = p.mean(0)
        f.update(p, s, col, camera=cam)
        assert len(f) <= cap
        if i >= 3:
            # this frame's own voxels are the nearest to its camera: all survive
            assert (f.rows_of(f.voxel_keys(p)) >= 0).all()
    d = (f.points() - frames[-1][0].mean(0)).norm(dim=1)
    unbounded = SemanticFusion(C, VOX)
    for fr in frames:
        unbounded.update(*fr)
    assert (
        len(unbounded) > cap
        and d.max() < (unbounded.points() - frames[-1][0].mean(0)).norm(dim=1).max()
    )
    with pytest.raises(ValueError, match="camera"):
        SemanticFusion(C, VOX, max_voxels=10).update(*frames[0])


def test_empty_frame_is_a_no_op():
    f = SemanticFusion(C, VOX)
    f.update(torch.zeros((0, 3)), torch.zeros((0, C)), torch.zeros((0, 3)))
    assert len(f) == 0 and f.points().shape == (0, 3) and f.labels().shape == (0,)
