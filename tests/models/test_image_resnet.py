"""ResNet encoders, blocks and image normalisation (online3d.models.image.resnet)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from online3d.models.image.resnet import (
    IMAGENET_MEAN,
    IMAGENET_STD,
    BasicBlock,
    Bottleneck,
    build_resnet,
    normalize_image,
    resnet18,
    resnet34,
    resnet50,
)


def _bn(x: torch.Tensor, bn: torch.nn.BatchNorm2d) -> torch.Tensor:
    """Eval-mode batch norm written out by hand."""
    shape = (1, -1, 1, 1)
    xhat = (x - bn.running_mean.view(shape)) / torch.sqrt(bn.running_var.view(shape) + bn.eps)
    return xhat * bn.weight.view(shape) + bn.bias.view(shape)


# ----------------------------------------------------------------------------- normalisation


def test_normalize_image_matches_hand_computation() -> None:
    rgb = np.array(
        [[[0, 128, 255], [10, 20, 30]], [[255, 255, 255], [124, 116, 104]]], dtype=np.uint8
    )
    out = normalize_image(torch.from_numpy(rgb))
    assert out.shape == (1, 3, 2, 2) and out.dtype == torch.float32
    for y in range(2):
        for x in range(2):
            for c in range(3):
                expected = (rgb[y, x, c] / 255.0 - IMAGENET_MEAN[c]) / IMAGENET_STD[c]
                assert out[0, c, y, x].item() == pytest.approx(expected, abs=1e-5)
    # (124, 116, 104) / 255 is the ImageNet mean to 3 decimals: close to 0 after normalising
    assert out[0, :, 1, 1].abs().max().item() < 0.01
    assert out[0, 0, 0, 0].item() == pytest.approx(-0.485 / 0.229, abs=1e-5)


def test_normalize_image_batch_numpy_and_errors() -> None:
    gen = torch.Generator().manual_seed(0)
    rgb = torch.randint(0, 256, (3, 5, 7, 3), generator=gen, dtype=torch.uint8)
    out = normalize_image(rgb)
    assert out.shape == (3, 3, 5, 7) and out.is_contiguous()
    single = normalize_image(rgb[1].numpy())
    torch.testing.assert_close(single[0], out[1])
    with pytest.raises(ValueError, match="uint8"):
        normalize_image(rgb.float())
    with pytest.raises(ValueError, match=r"\(H, W, 3\)"):
        normalize_image(rgb[..., :2])


# ----------------------------------------------------------------------------- blocks


@pytest.mark.parametrize("stride,cin,planes", [(1, 8, 8), (2, 8, 16), (1, 4, 8)])
def test_basic_block_matches_reference(stride: int, cin: int, planes: int, randomise_bn) -> None:
    gen = torch.Generator().manual_seed(1)
    blk = BasicBlock(cin, planes, stride)
    randomise_bn(blk, gen)
    blk.eval()
    x = torch.randn(2, cin, 9, 11, generator=gen)
    y = blk(x)
    assert y.shape == (2, planes, math.ceil(9 / stride), math.ceil(11 / stride))
    assert (blk.downsample is None) == (stride == 1 and cin == planes)
    h = F.relu(_bn(F.conv2d(x, blk.conv1.weight, stride=stride, padding=1), blk.bn1))
    h = _bn(F.conv2d(h, blk.conv2.weight, padding=1), blk.bn2)
    if blk.downsample is None:
        identity = x
    else:
        identity = _bn(F.conv2d(x, blk.downsample[0].weight, stride=stride), blk.downsample[1])
    torch.testing.assert_close(y, F.relu(h + identity), atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("stride,cin,planes", [(1, 16, 4), (2, 8, 4), (1, 4, 4)])
def test_bottleneck_matches_reference(stride: int, cin: int, planes: int, randomise_bn) -> None:
    gen = torch.Generator().manual_seed(2)
    blk = Bottleneck(cin, planes, stride)
    randomise_bn(blk, gen)
    blk.eval()
    x = torch.randn(2, cin, 10, 7, generator=gen)
    y = blk(x)
    assert y.shape == (2, 4 * planes, math.ceil(10 / stride), math.ceil(7 / stride))
    assert (blk.downsample is None) == (stride == 1 and cin == 4 * planes)
    h = F.relu(_bn(F.conv2d(x, blk.conv1.weight), blk.bn1))
    h = F.relu(_bn(F.conv2d(h, blk.conv2.weight, stride=stride, padding=1), blk.bn2))
    h = _bn(F.conv2d(h, blk.conv3.weight), blk.bn3)
    if blk.downsample is None:
        identity = x
    else:
        identity = _bn(F.conv2d(x, blk.downsample[0].weight, stride=stride), blk.downsample[1])
    torch.testing.assert_close(y, F.relu(h + identity), atol=1e-5, rtol=1e-5)


# ----------------------------------------------------------------------------- parameter counts


def _count_resnet(layers: list[int], bottleneck: bool, width: int, cin: int = 3) -> int:
    """Parameters of a torchvision-layout ResNet without fc, counted by hand (conv + BN)."""
    total = cin * width * 49 + 2 * width  # stem conv 7x7 + BN
    channels = width
    exp = 4 if bottleneck else 1
    for k, n in enumerate(layers):
        p = width * 2**k
        for j in range(n):
            stride = 2 if (k > 0 and j == 0) else 1
            if bottleneck:
                total += channels * p + 2 * p + 9 * p * p + 2 * p + p * 4 * p + 2 * 4 * p
            else:
                total += 9 * channels * p + 2 * p + 9 * p * p + 2 * p
            if stride != 1 or channels != p * exp:
                total += channels * p * exp + 2 * p * exp
            channels = p * exp
    return total


def _n_params(m: torch.nn.Module) -> int:
    return sum(p.numel() for p in m.parameters())


def test_parameter_counts_match_torchvision_without_fc() -> None:
    # torchvision totals minus the fc layer (512*1000+1000, 2048*1000+1000)
    known = {18: 11_689_512 - 513_000, 34: 21_797_672 - 513_000, 50: 25_557_032 - 2_049_000}
    assert known == {18: 11_176_512, 34: 21_284_672, 50: 23_508_032}
    assert _n_params(resnet18()) == known[18] == _count_resnet([2, 2, 2, 2], False, 64)
    assert _n_params(resnet34()) == known[34] == _count_resnet([3, 4, 6, 3], False, 64)
    assert _n_params(resnet50()) == known[50] == _count_resnet([3, 4, 6, 3], True, 64)


@pytest.mark.parametrize("width", [8, 16, 32])
def test_parameter_counts_scale_with_width(width: int) -> None:
    assert _n_params(resnet18(width=width)) == _count_resnet([2, 2, 2, 2], False, width)
    assert _n_params(resnet50(width=width)) == _count_resnet([3, 4, 6, 3], True, width)
    assert _n_params(resnet34(in_channels=4, width=width)) == _count_resnet(
        [3, 4, 6, 3], False, width, cin=4
    )


# ----------------------------------------------------------------------------- encoder


@pytest.mark.parametrize("depth,width", [(18, 16), (34, 8), (50, 8)])
@pytest.mark.parametrize("hw", [(60, 80), (61, 83)])
def test_encode_shapes_and_strides(depth: int, width: int, hw: tuple[int, int]) -> None:
    model = build_resnet(depth, width=width).eval()
    exp = 4 if depth == 50 else 1
    assert model.out_channels == [
        width,
        width * exp,
        2 * width * exp,
        4 * width * exp,
        8 * width * exp,
    ]
    assert model.strides == [2, 4, 8, 16, 32]
    h, w = hw
    with torch.no_grad():
        feats = model.encode(torch.randn(2, 3, h, w))
    assert len(feats) == 5
    for f, c, s in zip(feats, model.out_channels, model.strides, strict=True):
        assert f.shape == (2, c, math.ceil(h / s), math.ceil(w / s))


def test_encode_rejects_bad_input_and_depth() -> None:
    model = resnet18(width=8)
    with pytest.raises(ValueError, match="normalize_image"):
        model.encode(torch.randn(2, 60, 80, 3))
    with pytest.raises(ValueError, match="18, 34 or 50"):
        build_resnet(101)


def test_resnet_gradients_finite_for_every_parameter() -> None:
    torch.manual_seed(0)
    model = resnet18(width=8)
    feats = model(torch.randn(2, 3, 61, 83))
    sum(f.square().mean() for f in feats).backward()
    for name, p in model.named_parameters():
        assert p.grad is not None, f"no gradient for {name}"
        assert torch.isfinite(p.grad).all(), f"non-finite gradient for {name}"
        assert p.grad.abs().sum() > 0, f"zero gradient for {name}"


def test_initialisation_kaiming_and_bn() -> None:
    torch.manual_seed(0)
    model = resnet18(width=16)
    for m in model.modules():
        if isinstance(m, torch.nn.BatchNorm2d):
            assert torch.equal(m.weight, torch.ones_like(m.weight))
            assert torch.equal(m.bias, torch.zeros_like(m.bias))
    conv = model.layer4[1].conv2  # 128 -> 128, 3x3: fan_out = 128 * 9
    expected_std = math.sqrt(2.0 / (128 * 9))
    assert conv.weight.std().item() == pytest.approx(expected_std, rel=0.03)
    assert abs(conv.weight.mean().item()) < 0.05 * expected_std


def test_channels_last_max_pool_equals_the_nchw_pool(monkeypatch):
    """The stem's max pool runs through a channels-last copy on the CPU: the same levels and the
    same input gradients as the plain NCHW pool, and contiguous levels."""
    from online3d.models.image import resnet

    torch.manual_seed(0)
    model = build_resnet(18, width=8)
    x = torch.randn(2, 3, 45, 61)
    runs = []
    for plain in (True, False):
        if plain:
            monkeypatch.setattr(resnet, "_max_pool", lambda pool, t: pool(t))
        else:
            monkeypatch.undo()
        xi = x.clone().requires_grad_(True)
        levels = model.encode(xi)
        sum(level.square().sum() for level in levels).backward()
        runs.append((levels, xi.grad))
    (ref, ref_grad), (got, got_grad) = runs
    for a, b in zip(got, ref, strict=True):
        assert a.is_contiguous()
        assert torch.equal(a, b)
    torch.testing.assert_close(got_grad, ref_grad, rtol=1e-5, atol=1e-6)
