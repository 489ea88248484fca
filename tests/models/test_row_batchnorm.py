"""RowBatchNorm1d: batch norm on sparse rows that also takes a single row in train mode."""

from __future__ import annotations

import torch
from torch import nn

from online3d.models.norm import RowBatchNorm1d, eval_affine


def _pair(c: int = 4) -> tuple[RowBatchNorm1d, nn.BatchNorm1d]:
    a, b = RowBatchNorm1d(c), nn.BatchNorm1d(c)
    with torch.no_grad():
        for m in (a, b):
            m.weight.copy_(torch.arange(1.0, c + 1))
            m.bias.fill_(0.5)
            m.running_mean.fill_(0.2)
            m.running_var.fill_(2.0)
    return a, b


def test_many_rows_are_plain_batch_norm_in_both_modes():
    a, b = _pair()
    x = torch.randn(7, 4, generator=torch.Generator().manual_seed(0))
    for train in (True, False):
        a.train(train)
        b.train(train)
        assert torch.allclose(a(x), b(x))
        assert torch.allclose(a.running_mean, b.running_mean)


def test_one_row_in_training_uses_and_keeps_the_running_statistics():
    a, b = _pair()
    x = torch.randn(1, 4, requires_grad=True)
    a.train()
    y = a(x)
    b.eval()
    assert torch.allclose(y, b(x))
    assert torch.equal(a.running_mean, torch.full((4,), 0.2))  # not updated
    y.sum().backward()
    assert a.weight.grad is not None and x.grad is not None
    assert set(a.state_dict()) == set(b.state_dict())  # checkpoints load either way


def test_eval_affine_folds_a_batch_norm_and_the_bias_before_it():
    """bn(y + bias) = y * scale + shift in eval mode, with and without a bias."""
    torch.manual_seed(0)
    bn = torch.nn.BatchNorm1d(6).eval()
    with torch.no_grad():
        bn.weight.normal_()
        bn.bias.normal_()
        bn.running_mean.normal_()
        bn.running_var.uniform_(0.2, 3.0)
    y, bias = torch.randn(10, 6), torch.randn(6)
    for b in (None, bias):
        scale, shift = eval_affine(bn, b)
        ref = bn(y if b is None else y + b)
        assert torch.allclose((y.double() * scale + shift).float(), ref, atol=1e-5)
