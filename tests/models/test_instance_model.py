"""TD3D-SV instance model: seg feats on the stem's voxels, training proposals, a tiny training
run, and disjoint instances on the points."""

from __future__ import annotations

import torch

from online3d.config import detector_small_config, replace
from online3d.data.preprocess import Batch
from online3d.factory.models import build_detector
from online3d.geometry.voxel import voxelize_points
from online3d.models.heads.td3d_mask import MaskHead, MaskHeadConfig
from online3d.models.perception.instance import (
    InstanceHeadConfig,
    InstanceSegmenter,
    SegFeats,
    exclusive_masks,
    voxel_instances,
)
from online3d.models.point.minkunet import MinkUNetConfig

BOXES = torch.tensor([[-1.0, 0.0, 0.0, -0.3, 0.6, 0.8], [0.2, 0.1, 0.0, 1.0, 0.7, 0.5]])
CLASSES = torch.tensor([2, 5])
INSTANCES = torch.tensor([7, 9])


def _batch(seed: int, n: int = 1200) -> tuple[Batch, torch.Tensor]:
    """Points on the surfaces of the two boxes (and a floor), with instance ids."""
    g = torch.Generator().manual_seed(seed)
    pts, inst = [], []
    for box, i in zip(BOXES, INSTANCES, strict=True):
        lo, size = box[:3], box[3:] - box[:3]
        p = lo + torch.rand(n // 3, 3, generator=g) * size
        face = torch.randint(0, 6, (n // 3,), generator=g)
        axis = face % 3
        p[torch.arange(len(p)), axis] = lo[axis] + (face // 3).float() * size[axis]
        pts.append(p)
        inst.append(torch.full((len(p),), int(i)))
    floor = torch.rand(n // 3, 3, generator=g) * torch.tensor([2.4, 1.2, 0.0]) - torch.tensor(
        [1.2, 0.0, 0.0]
    )
    pts.append(floor)
    inst.append(torch.zeros(len(floor), dtype=torch.int64))
    p = torch.cat(pts)
    batch = Batch(
        p, torch.rand(len(p), 3, generator=g), torch.zeros(len(p), dtype=torch.int64),
        torch.zeros(1, 8, 8, 3, dtype=torch.uint8), torch.eye(3)[None], torch.eye(4)[None],
        None, torch.cat(inst), 1,
    )  # fmt: skip
    return batch, torch.cat(inst)


def _model() -> InstanceSegmenter:
    det = build_detector(replace(detector_small_config(width=8), image=None))
    unet = MinkUNetConfig(8, 8, (8, 8, 16, 16), (1, 1, 1, 1), (8, 8, 8, 8), (1, 1, 1, 1), 3)
    mask = MaskHeadConfig(unet=unet, num_classes=18)
    seg = SegFeats(det.backbone.stem_channels, det.backbone.out_channels[0], 8)
    return InstanceSegmenter(
        det, seg, MaskHead(mask), InstanceHeadConfig(seg_channels=8, mask=mask)
    )


def test_seg_feats_sit_on_the_stem_voxels_and_points_find_their_voxel():
    torch.manual_seed(0)
    model = _model().eval()
    batch, _ = _batch(0)
    with torch.no_grad():
        out = model(batch)
    vox, _, inverse = voxelize_points(batch.points, model.detector.voxel_size, batch=batch.batch)
    assert len(out.seg.features) == len(vox) and out.seg.features.shape[1] == 8
    assert torch.equal(out.point_voxel, inverse)
    assert torch.equal(
        torch.floor(out.centres / model.detector.voxel_size).long(), vox[:, 1:].long()
    )


def test_voxel_instances_take_the_majority():
    pv = torch.tensor([0, 0, 0, 1, 1, 2, 2, 2, 2])
    ins = torch.tensor([3, 5, 5, 4, 0, 8, 8, 1, 1])
    assert voxel_instances(pv, ins, 4).tolist() == [5, 0, 1, 0]  # ties to the smaller id


def test_tiny_training_run_lowers_the_loss():
    torch.manual_seed(0)
    model = _model()
    batch, inst = _batch(1)
    opt = torch.optim.AdamW(model.parameters(), lr=3e-3)
    det, masks = [], []
    for _ in range(25):
        loss = model.loss(model(batch), [BOXES], [CLASSES], [INSTANCES], inst)
        opt.zero_grad()
        loss["total"].backward()
        opt.step()
        det.append(loss["total"].item() - loss["mask"].item())
        masks.append(loss["mask"].item())
    assert det[-1] < 0.7 * det[0], det
    started = [m for m in masks if m > 0]  # proposals reach the mask stage after a few steps
    assert len(started) >= 10 and started[-1] < 0.8 * started[0], masks


def test_predicted_instances_are_disjoint_on_the_points():
    torch.manual_seed(0)
    model = _model().eval()
    model.config = replace(model.config, test_score=0.0)
    batch, _ = _batch(2)
    with torch.no_grad():
        (pred,) = model.predict(model(batch), batch)
    assert pred.masks.shape[1] == len(batch.points)
    assert int(pred.masks.sum(0).max()) <= 1
    assert torch.all(pred.scores[:-1] >= pred.scores[1:])


def test_exclusive_masks_give_each_point_to_the_best_score():
    m = torch.tensor([[1, 1, 0, 0], [0, 1, 1, 0], [0, 1, 0, 0]], dtype=torch.bool)
    out = exclusive_masks(
        m, torch.tensor([0.2, 0.9, 0.5]), torch.tensor([0, 1, 2]), torch.zeros(3, 6)
    )
    assert out.masks.tolist() == [[False, True, True, False], [True, False, False, False]]
    assert out.classes.tolist() == [1, 0]  # the third lost its only point: dropped
