"""Auxiliary 2D segmentation head and loss (online3d.models.image.heads)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from online3d.models.image.heads import Aux2DSegHead, aux_seg_loss


def _bilinear_naive(x: np.ndarray, out_h: int, out_w: int) -> np.ndarray:
    """Bilinear resampling, half-pixel centres (align_corners=False), edges clamped."""
    c, h, w = x.shape
    out = np.zeros((c, out_h, out_w))
    for i in range(out_h):
        sy = max((i + 0.5) * h / out_h - 0.5, 0.0)
        y0 = min(int(math.floor(sy)), h - 1)
        y1, fy = min(y0 + 1, h - 1), sy - y0
        for j in range(out_w):
            sx = max((j + 0.5) * w / out_w - 0.5, 0.0)
            x0 = min(int(math.floor(sx)), w - 1)
            x1, fx = min(x0 + 1, w - 1), sx - x0
            out[:, i, j] = (1 - fy) * ((1 - fx) * x[:, y0, x0] + fx * x[:, y0, x1]) + fy * (
                (1 - fx) * x[:, y1, x0] + fx * x[:, y1, x1]
            )
    return out


def _loss_naive(logits: torch.Tensor, labels: torch.Tensor, ignore: int, weights=None) -> float:
    lg = logits.detach().double().numpy()
    lb = labels.numpy()
    b, c = lg.shape[:2]
    h, w = lb.shape[1:]
    wts = np.ones(c) if weights is None else weights.double().numpy()
    num = den = 0.0
    for n in range(b):
        up = _bilinear_naive(lg[n], h, w)
        for i in range(h):
            for j in range(w):
                k = lb[n, i, j]
                if k == ignore:
                    continue
                z = up[:, i, j]
                logp = z[k] - (z.max() + math.log(np.exp(z - z.max()).sum()))
                num += -wts[k] * logp
                den += wts[k]
    return num / den


@pytest.mark.parametrize("hidden", [None, 6])
def test_head_shapes(hidden: int | None) -> None:
    head = Aux2DSegHead(8, 20, hidden_channels=hidden)
    logits = head(torch.randn(2, 8, 31, 42))
    assert logits.shape == (2, 20, 31, 42)
    with pytest.raises(ValueError, match="expected features"):
        head(torch.randn(2, 7, 31, 42))


def test_loss_matches_naive_upsample_and_cross_entropy() -> None:
    gen = torch.Generator().manual_seed(0)
    logits = torch.randn(2, 4, 3, 5, generator=gen) * 2
    labels = torch.randint(0, 4, (2, 7, 9), generator=gen)  # odd, not a multiple of 3x5
    labels[0, 0, :] = -1
    labels[1, 3:5, 2:6] = -1
    got = aux_seg_loss(logits, labels, ignore_index=-1)
    assert got.shape == () and got.item() == pytest.approx(_loss_naive(logits, labels, -1), 1e-5)
    weights = torch.tensor([0.5, 2.0, 1.0, 3.0])
    got_w = aux_seg_loss(logits, labels, class_weights=weights)
    assert got_w.item() == pytest.approx(_loss_naive(logits, labels, -1, weights), 1e-5)
    labels255 = torch.where(labels < 0, 255, labels)
    got_255 = aux_seg_loss(logits, labels255, ignore_index=255)
    assert got_255.item() == pytest.approx(got.item(), 1e-6)


def test_loss_all_ignored_is_zero_with_zero_gradient() -> None:
    logits = torch.randn(1, 3, 4, 4, requires_grad=True)
    loss = aux_seg_loss(logits, torch.full((1, 8, 8), -1, dtype=torch.int64))
    loss.backward()
    assert loss.item() == 0.0 and torch.equal(logits.grad, torch.zeros_like(logits))


def test_loss_rejects_bad_labels() -> None:
    logits = torch.randn(2, 3, 4, 4)
    with pytest.raises(ValueError, match="outside 0..2"):
        aux_seg_loss(logits, torch.full((2, 8, 8), 3, dtype=torch.int64))
    with pytest.raises(ValueError, match="int64"):
        aux_seg_loss(logits, torch.zeros(2, 8, 8, dtype=torch.int32))
    with pytest.raises(ValueError, match="labels must be"):
        aux_seg_loss(logits, torch.zeros(1, 8, 8, dtype=torch.int64))
    with pytest.raises(ValueError, match="class_weights"):
        aux_seg_loss(logits, torch.zeros(2, 8, 8, dtype=torch.int64), class_weights=torch.ones(4))


def test_head_gradients_finite() -> None:
    torch.manual_seed(0)
    head = Aux2DSegHead(8, 5, hidden_channels=4)
    loss = aux_seg_loss(head(torch.randn(2, 8, 6, 7)), torch.randint(0, 5, (2, 12, 14)))
    loss.backward()
    for name, p in head.named_parameters():
        assert p.grad is not None and torch.isfinite(p.grad).all(), name
