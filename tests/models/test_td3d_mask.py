"""TD3D's mask stage: forward / backward on a tiny input, the losses' targets, mask read-out."""

from __future__ import annotations

import torch

from online3d.models.heads.roi import roi_batch, roi_voxels
from online3d.models.heads.td3d_mask import MaskHead, MaskHeadConfig, mask_loss, read_masks
from online3d.models.point.minkunet import MinkUNetConfig


def _tiny_config() -> MaskHeadConfig:
    unet = MinkUNetConfig(8, 8, (8, 8, 16, 16), (1, 1, 1, 1), (8, 8, 8, 8), (1, 1, 1, 1), 3)
    return MaskHeadConfig(unet=unet, num_classes=3)


def _scene():
    g = torch.Generator().manual_seed(0)
    world = torch.unique(torch.randint(0, 12, (300, 3), generator=g), dim=0)
    centres = (world.float() + 0.5) * 0.1
    inst = torch.where(centres[:, 0] < 0.6, 1, 2).long()
    boxes = torch.tensor([[0.0, 0, 0, 0.6, 1.2, 1.2], [0.5, 0, 0, 1.2, 1.2, 1.2]])
    return world, centres, inst, boxes


def test_mask_stage_forward_backward_on_a_tiny_input():
    torch.manual_seed(0)
    cfg = _tiny_config()
    head = MaskHead(cfg)
    world, centres, inst, boxes = _scene()
    feats = torch.randn(len(world), 8, requires_grad=True)
    rois = roi_voxels(centres, boxes, margin=0.0, min_voxels=10)
    assert rois.num_rois == 2
    x, _ = roi_batch(feats, world, rois)
    logits = head(x)
    assert logits.shape == (len(rois.rows), 4)
    losses = mask_loss(logits, rois, inst, torch.tensor([1, 2]), torch.tensor([0, 2]), cfg)
    assert torch.isfinite(losses["mask"])
    losses["mask"].backward()
    assert feats.grad is not None and feats.grad.abs().sum() > 0  # gradients reach the seg feats
    assert all(p.grad is not None for p in head.out.parameters())
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in head.unet.parameters())


def test_mask_loss_targets_follow_the_roi_instance():
    cfg = _tiny_config()
    world, centres, inst, boxes = _scene()
    rois = roi_voxels(centres, boxes, margin=0.0, min_voxels=10)
    fg_target = (inst[rois.rows] == torch.tensor([1, 2])[rois.roi]).float()
    perfect = torch.full((len(rois.rows), 4), -20.0)
    perfect[:, -1] = torch.where(fg_target > 0, 20.0, -20.0)
    cls = torch.tensor([0, 2])
    perfect[fg_target > 0, cls[rois.roi][fg_target > 0]] = 20.0
    good = mask_loss(perfect, rois, inst, torch.tensor([1, 2]), cls, cfg)["mask"]
    swapped = mask_loss(perfect, rois, inst, torch.tensor([2, 1]), cls, cfg)["mask"]
    assert good < 1e-6 < swapped


def test_read_masks_thresholds_and_scores():
    world, centres, inst, boxes = _scene()
    rois = roi_voxels(centres, boxes, margin=0.0, min_voxels=10)
    logits = torch.zeros(len(rois.rows), 4)
    logits[:, -1] = torch.where(inst[rois.rows] == (rois.roi + 1), 2.0, -3.0)
    masks, mean_fg = read_masks(logits, rois, len(world), threshold=0.2)
    for r, i in enumerate((1, 2)):
        inside_box = torch.zeros(len(world), dtype=torch.bool)
        inside_box[rois.rows[rois.roi == r]] = True
        assert torch.equal(masks[r], inside_box & (inst == i))
    assert torch.allclose(mean_fg, torch.sigmoid(torch.tensor(2.0)).expand(2))
