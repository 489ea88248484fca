"""Online instance segmentation of a sequence: masks on the accumulated points, GT mapping."""

from __future__ import annotations

import numpy as np
import torch

from online3d.config import instance_small_config, replace
from online3d.data.preprocess import FrameInput
from online3d.eval.instance import InstanceEvaluator
from online3d.eval.instance_eval import run_instance_sequence, sequence_instance_truth
from online3d.factory.models import build_instance_segmenter


def _frames() -> list[FrameInput]:
    g = torch.Generator().manual_seed(0)
    frames = []
    for t, (lo, hi) in enumerate(((-1.2, -0.2), (-0.4, 0.6), (0.4, 1.2))):
        p = torch.rand(900, 3, generator=g) * torch.tensor([hi - lo, 1.0, 0.8]) + torch.tensor(
            [lo, 0, 0]
        )
        inst = torch.where(p[:, 0] < 0.0, 3, 4).long()
        labels = torch.where(inst == 3, 2, 7).long()  # cabinet, bookshelf (SCANNET20)
        frames.append(
            FrameInput(
                p,
                torch.rand(900, 3, generator=g),
                torch.zeros(900, 2),
                torch.zeros(8, 8, 3, dtype=torch.uint8),
                torch.eye(3),
                torch.eye(4),
                labels,
                inst,
                t,
                "synthetic",
            )  # fmt: skip
        )
    return frames


def _model(**head):
    cfg = instance_small_config(width=8)
    cfg = replace(cfg, detector=replace(cfg.detector, image=None), head=replace(cfg.head, **head))
    torch.manual_seed(0)
    model = build_instance_segmenter(cfg).eval()
    with torch.no_grad():
        model.mask_head.out.bias[-1] = 8.0  # every ROI voxel foreground
    return model


def test_sequence_instances_are_disjoint_masks_on_the_accumulated_points():
    frames = _frames()
    res = run_instance_sequence(_model(test_score=0.0), frames)
    n = sum(len(f.points) for f in frames)
    assert res.masks.shape == (len(res.scores), n) and len(res.scores) > 0
    assert int(res.masks.sum(0).max()) <= 1
    assert res.masks.any(1).all() and torch.all(res.scores[:-1] >= res.scores[1:])
    ids, cls = sequence_instance_truth(frames)
    ev = InstanceEvaluator()
    ev.add_scene(res.masks.numpy(), res.scores.numpy(), res.classes.numpy(), ids, cls)
    out = ev.compute()
    assert 0.0 <= out["AP@0.25"] <= 1.0


def test_points_whose_voxels_left_the_memory_have_no_instance():
    frames = _frames()
    res = run_instance_sequence(_model(test_score=0.0, seg_memory_voxels=300), frames)
    first = len(frames[0].points)
    early = frames[0].points[:, 0] < -0.45  # only the first frame saw these
    assert len(res.scores) > 0 and res.masks[:, first:].any()
    assert not res.masks[:, :first][:, early].any()


def test_truth_maps_semantic_labels_to_object_classes_and_void():
    f = _frames()[0]
    f.labels[:3] = torch.tensor([0, 1, -1])  # wall, floor, ignored
    ids, cls = sequence_instance_truth([f])
    assert cls[:3].tolist() == [-1, -1, -1]
    assert set(np.unique(cls[3:]).tolist()) <= {0, 5}  # cabinet -> 0, bookshelf -> 5
