"""ROI gathering of the instance model against a naive per-box crop."""

from __future__ import annotations

import pytest
import torch

from online3d.models.heads import roi as roi_mod
from online3d.models.heads.roi import roi_batch, roi_voxels


def _scene(seed: int):
    g = torch.Generator().manual_seed(seed)
    world = torch.unique(torch.randint(-30, 30, (900, 3), generator=g), dim=0)
    centres = (world.float() + 0.5) * 0.05
    vb = torch.randint(0, 2, (len(world),), generator=g)
    lo = torch.rand(12, 3, generator=g) * 3 - 2
    boxes = torch.cat([lo, lo + torch.rand(12, 3, generator=g) * 2.0], dim=1)
    boxes[3, 3:] = boxes[3, :3] + 0.01  # a tiny box: dropped
    bb = torch.randint(0, 2, (12,), generator=g)
    return world, centres, vb, boxes, bb


def _naive(centres, vb, boxes, bb, margin, min_voxels):
    rows, rois, kept = [], [], []
    for k in range(len(boxes)):
        idx = [
            n
            for n in range(len(centres))
            if vb[n] == bb[k]
            and all(
                boxes[k, a] - margin <= centres[n, a] <= boxes[k, 3 + a] + margin for a in range(3)
            )
        ]
        if len(idx) > min_voxels:
            rows += idx
            rois += [len(kept)] * len(idx)
            kept.append(k)
    return rows, rois, kept


@pytest.mark.parametrize("seed", [0, 1])
def test_roi_voxels_equal_a_naive_crop(seed):
    world, centres, vb, boxes, bb = _scene(seed)
    got = roi_voxels(centres, boxes, vb, bb, margin=0.08, min_voxels=10)
    rows, rois, kept = _naive(centres, vb, boxes, bb, 0.08, 10)
    assert got.rows.tolist() == rows
    assert got.roi.tolist() == rois
    assert got.kept.tolist() == kept
    assert 3 not in kept and 0 < len(kept) < len(boxes)


def test_chunked_gathering_equals_one_block(monkeypatch):
    world, centres, vb, boxes, bb = _scene(2)
    whole = roi_voxels(centres, boxes, vb, bb)
    monkeypatch.setattr(roi_mod, "_CHUNK", len(centres) * 2)  # two boxes per block
    parts = roi_voxels(centres, boxes, vb, bb)
    for a, b in ((whole.rows, parts.rows), (whole.roi, parts.roi), (whole.kept, parts.kept)):
        assert torch.equal(a, b)


def test_roi_batch_makes_one_sample_per_roi_with_duplicates():
    world = torch.tensor([[0, 0, 0], [1, 0, 0], [2, 0, 0], [3, 0, 0]])
    centres = (world.float() + 0.5) * 0.1
    feats = torch.arange(8, dtype=torch.float32).view(4, 2)
    boxes = torch.tensor([[0.0, 0, 0, 0.26, 0.1, 0.1], [0.1, 0, 0, 0.4, 0.1, 0.1]])
    rois = roi_voxels(centres, boxes, margin=0.0, min_voxels=1)
    assert rois.rows.tolist() == [0, 1, 2, 1, 2, 3] and rois.roi.tolist() == [0, 0, 0, 1, 1, 1]
    t, origin = roi_batch(feats, world, rois)
    assert t.batch_size == 2
    assert torch.equal(t.features, feats[rois.rows])
    assert t.indices[:, 0].tolist() == rois.roi.tolist()
    assert torch.equal(t.indices[:, 1:].long() + origin, world[rois.rows])


def test_mismatched_batch_ids_are_refused():
    with pytest.raises(ValueError, match="batch ids"):
        roi_voxels(
            torch.zeros(5, 3), torch.zeros(2, 6), voxel_batch=torch.zeros(4, dtype=torch.int64)
        )
