"""ResNet-UNet image model, output stride 2 (online3d.models.image.unet)."""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F

from online3d.models.image.heads import Aux2DSegHead, aux_seg_loss
from online3d.models.image.resnet import resnet18
from online3d.models.image.unet import ResNetUNet, UpBlock, build_resnet_unet


@pytest.mark.parametrize("depth,width", [(18, 16), (50, 8)])
@pytest.mark.parametrize("shape", [(2, 3, 60, 80), (3, 3, 61, 83), (1, 3, 33, 17)])
def test_output_shape_is_ceil_half(depth: int, width: int, shape: tuple[int, ...]) -> None:
    model = build_resnet_unet(depth, width, out_channels=24).eval()
    assert model.out_stride == 2 and model.out_channels == 24
    assert model.encoder_strides == [2, 4, 8, 16, 32]
    b, _, h, w = shape
    with torch.no_grad():
        out = model(torch.randn(*shape))
    assert out.shape == (b, 24, math.ceil(h / 2), math.ceil(w / 2))
    assert out.dtype == torch.float32


def test_forward_equals_decode_of_encode_and_decode_uses_levels() -> None:
    torch.manual_seed(0)
    model = build_resnet_unet(18, 8, out_channels=16).eval()
    x = torch.randn(2, 3, 61, 83)
    with torch.no_grad():
        out = model(x)
        feats = model.encode(x)
        assert len(feats) == 5
        assert [f.shape[1] for f in feats] == model.encoder_channels
        torch.testing.assert_close(model.decode(feats), out, rtol=0, atol=0)
        # what an adapter does: change the two deepest levels; the output must follow
        for level in (3, 4):
            changed = list(feats)
            changed[level] = changed[level] + 1.0
            assert not torch.allclose(model.decode(changed), out)


def test_decode_reports_a_level_with_the_wrong_shape() -> None:
    model = build_resnet_unet(18, 8, out_channels=16).eval()
    feats = model.encode(torch.randn(1, 3, 32, 32))
    feats[3] = torch.zeros(1, feats[3].shape[1] + 1, 2, 2)
    with pytest.raises(ValueError, match="level 3"):
        model.decode(feats)
    with pytest.raises(ValueError, match="5 encoder levels"):
        model.decode(feats[:4])
    with pytest.raises(ValueError, match="decoder_channels"):
        ResNetUNet(resnet18(width=8), [8, 8, 8], 4)


def test_up_block_matches_reference_on_odd_sizes() -> None:
    torch.manual_seed(1)
    blk = UpBlock(6, 4, 5).eval()
    x, skip = torch.randn(2, 6, 4, 6), torch.randn(2, 4, 7, 11)
    with torch.no_grad():
        y = blk(x, skip)
        up = F.interpolate(x, size=(7, 11), mode="bilinear", align_corners=False)
        ref = blk.conv2(blk.conv1(torch.cat([up, skip], 1)))
    assert y.shape == (2, 5, 7, 11)
    torch.testing.assert_close(y, ref)
    # upsampled channels come first in the concat: changing only x must change y
    with torch.no_grad():
        assert not torch.allclose(blk(x + 1.0, skip), y)


def test_unet_gradients_finite_for_every_parameter() -> None:
    torch.manual_seed(0)
    model = build_resnet_unet(18, 8, out_channels=8)
    out = model(torch.randn(2, 3, 61, 83))
    out.square().mean().backward()
    for name, p in model.named_parameters():
        assert p.grad is not None, f"no gradient for {name}"
        assert torch.isfinite(p.grad).all(), f"non-finite gradient for {name}"
        assert p.grad.abs().sum() > 0, f"zero gradient for {name}"


def test_tiny_overfit_with_aux_seg_head() -> None:
    """ResNetUNet + Aux2DSegHead memorise one batch of random labels (constant on 2x2 cells,
    the output stride) within 100 Adam steps: loss drops by at least 50 %."""
    torch.manual_seed(0)
    num_classes = 5
    model = build_resnet_unet(18, 16, out_channels=32)
    head = Aux2DSegHead(32, num_classes)
    x = torch.randn(2, 3, 32, 48)
    cells = torch.randint(0, num_classes, (2, 16, 24))
    labels = cells.repeat_interleave(2, dim=1).repeat_interleave(2, dim=2)
    labels[0, :4, :4] = -1  # ignored pixels take part too
    opt = torch.optim.Adam([*model.parameters(), *head.parameters()], lr=1e-2)
    first = None
    loss = torch.tensor(float("inf"))
    for _ in range(100):
        loss = aux_seg_loss(head(model(x)), labels, ignore_index=-1)
        first = loss.item() if first is None else first
        opt.zero_grad()
        loss.backward()
        opt.step()
        if loss.item() < 0.25 * first:
            break
    assert first == pytest.approx(math.log(num_classes), rel=0.1)  # near-uniform start
    assert loss.item() <= 0.5 * first
