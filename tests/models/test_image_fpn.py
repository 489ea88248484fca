"""ResNet + FPN image model (online3d.models.image.fpn)."""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F

from online3d.models.image.fpn import FPN, build_resnet_fpn
from online3d.models.image.resnet import resnet18


def _nearest_by_index(x: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """Nearest resampling written as index gathering: out[i] = in[floor(i * h_in / h_out)]."""
    h_in, w_in = x.shape[-2:]
    rows = [min(int(i * h_in / size[0]), h_in - 1) for i in range(size[0])]
    cols = [min(int(j * w_in / size[1]), w_in - 1) for j in range(size[1])]
    return x[:, :, rows][:, :, :, cols]


@pytest.mark.parametrize("depth,width", [(18, 16), (50, 8)])
@pytest.mark.parametrize("shape", [(2, 3, 60, 80), (3, 3, 61, 83)])
def test_pyramid_shapes_and_strides(depth: int, width: int, shape: tuple[int, ...]) -> None:
    model = build_resnet_fpn(depth, width, out_channels=24).eval()
    assert model.out_strides == [4, 8, 16, 32]
    b, _, h, w = shape
    with torch.no_grad():
        maps = model(torch.randn(*shape))
    assert len(maps) == 4
    for m, s in zip(maps, model.out_strides, strict=True):
        assert m.shape == (b, 24, math.ceil(h / s), math.ceil(w / s))


def test_other_levels() -> None:
    model = FPN(resnet18(width=8), 12, levels=(3, 4, 5)).eval()
    assert model.out_strides == [8, 16, 32]
    with torch.no_grad():
        maps = model(torch.randn(1, 3, 61, 83))
    assert [tuple(m.shape[-2:]) for m in maps] == [(8, 11), (4, 6), (2, 3)]
    for bad in [(2, 2, 3), (5, 4), (0, 1), ()]:
        with pytest.raises(ValueError, match="levels"):
            FPN(resnet18(width=8), 12, levels=bad)


def test_decode_matches_naive_fpn_and_encode_decode() -> None:
    torch.manual_seed(0)
    model = build_resnet_fpn(18, 8, out_channels=10).eval()
    x = torch.randn(2, 3, 61, 83)
    with torch.no_grad():
        maps = model(x)
        feats = model.encode(x)
        for a, b in zip(model.decode(feats), maps, strict=True):
            torch.testing.assert_close(a, b, rtol=0, atol=0)
        # naive FPN with the same weights: laterals, top-down sum, output convs
        lat = [
            F.conv2d(feats[lv - 1], conv.weight, conv.bias)
            for conv, lv in zip(model.lateral, model.levels, strict=True)
        ]
        top = [None] * 4
        top[3] = lat[3]
        for i in (2, 1, 0):
            top[i] = lat[i] + _nearest_by_index(top[i + 1], tuple(lat[i].shape[-2:]))
        for i in range(4):
            conv = model.output[i]
            ref = F.conv2d(top[i], conv.weight, conv.bias, padding=1)
            torch.testing.assert_close(maps[i], ref, atol=1e-5, rtol=1e-5)
        # an adapter on res3 changes P2 and P3 but not P4 / P5
        changed = list(feats)
        changed[2] = changed[2] + 1.0
        out = model.decode(changed)
        assert not torch.allclose(out[0], maps[0]) and not torch.allclose(out[1], maps[1])
        torch.testing.assert_close(out[2], maps[2], rtol=0, atol=0)
        torch.testing.assert_close(out[3], maps[3], rtol=0, atol=0)


def test_decode_reports_a_level_with_the_wrong_shape() -> None:
    model = build_resnet_fpn(18, 8, out_channels=10).eval()
    feats = model.encode(torch.randn(1, 3, 32, 32))
    feats[4] = feats[4][:, :-1]
    with pytest.raises(ValueError, match="level 4"):
        model.decode(feats)


def test_fpn_gradients_finite_for_every_parameter() -> None:
    torch.manual_seed(0)
    model = build_resnet_fpn(18, 8, out_channels=8)
    maps = model(torch.randn(2, 3, 61, 83))
    sum(m.square().mean() for m in maps).backward()
    for name, p in model.named_parameters():
        assert p.grad is not None, f"no gradient for {name}"
        assert torch.isfinite(p.grad).all(), f"non-finite gradient for {name}"
        assert p.grad.abs().sum() > 0, f"zero gradient for {name}"
