"""Sparse residual building blocks (BN and ReLU act on the features of a sparse tensor).

In inference on the CPU (eval mode, no autograd, no autocast) each block folds its batch norms
into its convolutions: ``bn(conv(x)) = conv'(x) + b'`` with the weight scaled per output
channel and the shift added inside the GEMM (:func:`online3d.sparse.cpu_conv.cpu_conv_forward`
with ``gemm`` / ``bias``), so a block runs no batch-norm kernel and no separate bias add; the
folded weights are cached until a weight or a statistic changes
(:class:`~online3d.models.norm.FoldedWeights`). ``FOLD_BATCH_NORMS = False`` turns it off (the
tests compare both paths).
"""

from __future__ import annotations

from typing import Any

import torch
from torch import nn

from online3d.models.norm import FoldedWeights, RowBatchNorm1d, bn_tensors, eval_affine
from online3d.sparse import SparseConvTensor, SubMConv3d

FOLD_BATCH_NORMS = True


def _folds(module: nn.Module, x: SparseConvTensor) -> bool:
    """Whether ``module`` runs its folded inference path on ``x``."""
    return (
        FOLD_BATCH_NORMS
        and not module.training
        and not torch.is_grad_enabled()
        and x.features.device.type == "cpu"
        and x.features.dtype == torch.float32
        and not torch.is_autocast_enabled("cpu")
    )


def _fold(conv: nn.Module, bn: nn.BatchNorm1d) -> tuple[torch.Tensor, torch.Tensor]:
    """(K * C_in, C_out) GEMM weight and (C_out,) bias of ``bn(conv(x))`` (eval mode)."""
    from online3d.sparse.cpu_conv import gemm_weight  # CPU only: imports spconv

    scale, shift = eval_affine(bn, conv.bias)
    w = conv.weight.double() * scale.view(-1, *([1] * (conv.weight.ndim - 1)))
    return gemm_weight(conv, w.float()).contiguous(), shift.float()


def _sources(*pairs: tuple[nn.Module, nn.BatchNorm1d]) -> list[torch.Tensor]:
    out = []
    for conv, bn in pairs:
        out += [conv.weight, *bn_tensors(bn)] + ([] if conv.bias is None else [conv.bias])
    return out


def _conv(conv: nn.Module, x: SparseConvTensor, folded: tuple[torch.Tensor, torch.Tensor],
          relu: bool) -> SparseConvTensor:  # fmt: skip
    from online3d.sparse.cpu_conv import cpu_conv_forward

    out = cpu_conv_forward(conv, x, *folded)
    return out.replace_feature(out.features.relu_()) if relu else out


class SparseBNReLU(nn.Module):
    """BatchNorm (+ optional ReLU) on a sparse tensor's features.

    A single site in training (the coarsest level of a ROI mask network when every ROI is
    tiny) is normalised with the running statistics (:class:`RowBatchNorm1d`)."""

    def __init__(self, channels: int, relu: bool = True) -> None:
        super().__init__()
        self.bn = RowBatchNorm1d(channels)
        self.relu = relu

    def forward(self, x: SparseConvTensor) -> SparseConvTensor:
        f = self.bn(x.features)
        return x.replace_feature(f.relu() if self.relu else f)


class SparseConvBlock(nn.Module):
    """Any sparse conv layer followed by BN + ReLU."""

    def __init__(self, conv: nn.Module, channels: int, relu: bool = True) -> None:
        super().__init__()
        self.conv = conv
        self.norm = SparseBNReLU(channels, relu)
        self._folded = FoldedWeights()

    def forward(self, x: SparseConvTensor) -> SparseConvTensor:
        if _folds(self, x):
            pair = (self.conv, self.norm.bn)
            folded = self._folded.get(_sources(pair), x.features.dtype, x.features.device,
                                      lambda: _fold(*pair))  # fmt: skip
            return _conv(self.conv, x, folded, self.norm.relu)
        return self.norm(self.conv(x))


class SparseBasicBlock(nn.Module):
    """ResNet basic block with submanifold 3x3x3 convs: relu(bn(conv(relu(bn(conv x)))) + x).

    A 1x1 projection + BN maps the shortcut when the channel count changes.
    """

    def __init__(self, in_channels: int, out_channels: int, indice_key: str | None = None) -> None:
        super().__init__()
        self.conv1 = SubMConv3d(in_channels, out_channels, 3, indice_key=indice_key)
        self.norm1 = SparseBNReLU(out_channels)
        self.conv2 = SubMConv3d(out_channels, out_channels, 3, indice_key=indice_key)
        self.norm2 = SparseBNReLU(out_channels, relu=False)
        self.shortcut: nn.Module | None = None
        if in_channels != out_channels:
            self.shortcut = SparseConvBlock(
                SubMConv3d(in_channels, out_channels, 1), out_channels, relu=False
            )
        self._folded = FoldedWeights()

    def _pairs(self) -> list[tuple[nn.Module, Any]]:
        return [(self.conv1, self.norm1.bn), (self.conv2, self.norm2.bn)]

    def forward(self, x: SparseConvTensor) -> SparseConvTensor:
        if _folds(self, x):
            pairs = self._pairs()
            f1, f2 = self._folded.get(_sources(*pairs), x.features.dtype, x.features.device,
                                      lambda: [_fold(*p) for p in pairs])  # fmt: skip
            y = _conv(self.conv2, _conv(self.conv1, x, f1, True), f2, False)
            skip = x if self.shortcut is None else self.shortcut(x)  # folded on its own
            return y.replace_feature(y.features.add_(skip.features).relu_())
        y = self.norm2(self.conv2(self.norm1(self.conv1(x))))
        skip = x if self.shortcut is None else self.shortcut(x)
        return y.replace_feature((y.features + skip.features).relu())


def make_stage(in_channels: int, out_channels: int, blocks: int, key: str) -> nn.Sequential:
    """``blocks`` basic blocks sharing one kernel map (``key``); the first maps the channels."""
    layers = [SparseBasicBlock(in_channels, out_channels, indice_key=key)]
    layers += [
        SparseBasicBlock(out_channels, out_channels, indice_key=key) for _ in range(blocks - 1)
    ]
    return nn.Sequential(*layers)
