"""Batch norm over the rows (sites) of a sparse feature matrix that also takes one row.

An adapter's input can shrink to a single site in training (one clip per process, the first
frame, a coarse level, or a memory that projects onto one feature pixel); ``nn.BatchNorm1d``
raises there because one row has no batch variance. :class:`RowBatchNorm1d` normalises such
an input with the running statistics instead (and leaves them as they are). Parameters and
buffers are those of ``nn.BatchNorm1d``, so checkpoints load either way.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn


class RowBatchNorm1d(nn.BatchNorm1d):
    """``nn.BatchNorm1d`` on (N, C) rows; with N < 2 in train mode, the running statistics."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.training and x.shape[0] < 2:
            return F.batch_norm(
                x, self.running_mean, self.running_var, self.weight, self.bias,
                training=False, momentum=0.0, eps=self.eps,
            )  # fmt: skip
        return super().forward(x)


def eval_affine(
    bn: nn.BatchNorm1d | nn.BatchNorm2d, bias: torch.Tensor | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """(C,) float64 ``scale`` and ``shift`` of a batch norm in eval mode (on its running
    statistics) after a layer with output ``bias`` (or none): ``bn(y + bias) = y * scale +
    shift`` per channel, for folding it into that layer."""
    scale = bn.weight.double() / torch.sqrt(bn.running_var.double() + bn.eps)
    shift = bn.bias.double() - bn.running_mean.double() * scale
    return scale, shift if bias is None else shift + bias.double() * scale


def fold_conv2d(
    weight: torch.Tensor,
    bn: nn.BatchNorm1d | nn.BatchNorm2d,
    bias: torch.Tensor | None,
    dtype: torch.dtype,
    device: torch.device,
) -> tuple[torch.Tensor, torch.Tensor]:
    """A conv2d weight (C_out, C_in, kh, kw) with output ``bias`` and the eval-mode batch
    norm after it folded together: ``(weight, bias)`` in ``dtype`` on ``device``. A
    channels-last ``weight`` gives a channels-last folded weight (the perceiver puts the image
    convolutions' weights in that layout for oneDNN; an NCHW copy ran those layers ~20 %
    slower), any other a contiguous one."""
    scale, shift = eval_affine(bn, bias)
    wt = weight.double() * scale[:, None, None, None]
    channels_last = (weight.dim() == 4 and not weight.is_contiguous()
                     and weight.is_contiguous(memory_format=torch.channels_last))  # fmt: skip
    fmt = torch.channels_last if channels_last else torch.contiguous_format
    return (wt.to(device=device, dtype=dtype).contiguous(memory_format=fmt),
            shift.to(device=device, dtype=dtype))  # fmt: skip


class FoldedWeights:
    """A cache of inference weights derived from a module's tensors (batch norms folded into
    the layers before them): rebuilt whenever one of those tensors is replaced or written in
    place (an optimiser step, ``load_state_dict``) and for another dtype or device."""

    def __init__(self) -> None:
        self._key: tuple | None = None
        self._value: Any = None

    def get(self, sources: list[torch.Tensor], dtype: torch.dtype, device: torch.device,
            build: Callable[[], Any]) -> Any:  # fmt: skip
        """``build()`` (run without autograd), or its cached value while ``sources``,
        ``dtype`` and ``device`` are unchanged."""
        key = (dtype, str(device), tuple((t.data_ptr(), t._version) for t in sources))
        if self._key != key:
            with torch.no_grad():
                self._value = build()
            self._key = key
        return self._value


def bn_tensors(*norms: nn.modules.batchnorm._BatchNorm) -> list[torch.Tensor]:
    """The parameters and running statistics of batch norms (what a fold reads)."""
    return [t for bn in norms for t in (bn.weight, bn.bias, bn.running_mean, bn.running_var)]


class _SyncStats(torch.autograd.Function):
    """Batch statistics over every rank's rows: one all-reduce of (sum, sum of squares, count)
    in the forward pass and one of the two gradient sums in the backward pass, on every rank
    whatever its number of rows (an empty input joins with zeros), so the ranks' collectives
    stay in step."""

    @staticmethod
    def forward(ctx, x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor,
                running_mean: torch.Tensor, running_var: torch.Tensor, momentum: float,
                eps: float, group: object) -> torch.Tensor:  # fmt: skip
        import torch.distributed as dist

        c = x.shape[1]
        x64 = x.detach().to(torch.float64)
        stats = torch.cat([x64.sum(0), (x64 * x64).sum(0), x64.new_tensor([float(len(x))])])
        dist.all_reduce(stats, group=group)
        n = float(stats[-1])
        ctx.group, ctx.n = group, n
        if n < 2:  # too few rows on all ranks together: the running statistics (RowBatchNorm1d)
            mean, var = running_mean.to(torch.float64), running_var.to(torch.float64)
            ctx.global_stats = False
        else:
            mean = stats[:c] / n
            var = (stats[c : 2 * c] / n - mean * mean).clamp(min=0.0)
            ctx.global_stats = True
            with torch.no_grad():
                running_mean.mul_(1 - momentum).add_(momentum * mean.to(running_mean.dtype))
                unbiased = var * n / (n - 1)
                running_var.mul_(1 - momentum).add_(momentum * unbiased.to(running_var.dtype))
        invstd = torch.rsqrt(var + eps)
        xhat = ((x64 - mean) * invstd).to(x.dtype)
        ctx.save_for_backward(xhat, weight, invstd.to(x.dtype))
        return xhat * weight + bias

    @staticmethod
    def backward(ctx, grad: torch.Tensor):  # type: ignore[override]
        import torch.distributed as dist

        xhat, weight, invstd = ctx.saved_tensors
        g = grad * weight  # d loss / d xhat
        grad_w = (grad * xhat).sum(0)
        grad_b = grad.sum(0)
        if ctx.global_stats:
            sums = torch.cat([g.sum(0), (g * xhat).sum(0)]).to(torch.float64)
            dist.all_reduce(sums, group=ctx.group)
            c = g.shape[1]
            mean_g = (sums[:c] / ctx.n).to(g.dtype)
            mean_gx = (sums[c:] / ctx.n).to(g.dtype)
            grad_x = (g - mean_g - xhat * mean_gx) * invstd
        else:
            grad_x = g * invstd
        return grad_x, grad_w, grad_b, None, None, None, None, None


class SyncRowBatchNorm(nn.modules.batchnorm._BatchNorm):
    """Batch norm synchronised over the ranks of a process group (gloo or nccl), for any
    input ``(N, C, *)``: the statistics of all ranks' rows together, with
    :class:`RowBatchNorm1d`'s fallback (fewer than 2 rows over all ranks: the running
    statistics). Every rank must call it the same number of times per step; a rank with
    nothing to normalise calls it with an empty ``(0, C)`` input. Parameters and buffers are
    ``nn.BatchNorm1d``'s, so checkpoints load either way (:meth:`convert` and back).

    Args:
        group: the process group (default: the world).
    """

    def __init__(self, num_features: int, eps: float = 1e-5, momentum: float = 0.1,
                 affine: bool = True, group: object = None) -> None:  # fmt: skip
        super().__init__(num_features, eps, momentum, affine, track_running_stats=True)
        self.group = group

    def _check_input_dim(self, x: torch.Tensor) -> None:
        if x.dim() < 2:
            raise ValueError(f"SyncRowBatchNorm: expected (N, C, *) input, got {tuple(x.shape)}")

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        self._check_input_dim(x)
        if not self.training:
            return F.batch_norm(x, self.running_mean, self.running_var, self.weight, self.bias,
                                False, 0.0, self.eps)  # fmt: skip
        self.num_batches_tracked.add_(1)
        c = x.shape[1]
        rows = x.movedim(1, -1).reshape(-1, c)
        w = self.weight if self.weight is not None else x.new_ones(c)
        b = self.bias if self.bias is not None else x.new_zeros(c)
        y = _SyncStats.apply(rows, w, b, self.running_mean, self.running_var,
                             self.momentum if self.momentum is not None else 0.1, self.eps,
                             self.group)  # fmt: skip
        return y.reshape(*x.movedim(1, -1).shape).movedim(-1, 1)

    @classmethod
    def convert(cls, module: nn.Module, group: object = None) -> nn.Module:
        """``module`` with every batch norm (``nn.BatchNorm1d/2d/3d``, :class:`RowBatchNorm1d`)
        replaced by a synchronised one holding the same parameters and statistics."""
        if isinstance(module, nn.modules.batchnorm._BatchNorm) and not isinstance(module, cls):
            out = cls(module.num_features, module.eps, module.momentum or 0.1, module.affine,
                      group)  # fmt: skip
            with torch.no_grad():
                if module.affine:
                    out.weight.copy_(module.weight)
                    out.bias.copy_(module.bias)
                out.running_mean.copy_(module.running_mean)
                out.running_var.copy_(module.running_var)
                out.num_batches_tracked.copy_(module.num_batches_tracked)
            if module.affine:
                out.weight.requires_grad_(module.weight.requires_grad)
                out.bias.requires_grad_(module.bias.requires_grad)
            out.train(module.training)
            return out.to(module.running_mean.device)
        for name, child in module.named_children():
            new = cls.convert(child, group)
            if new is not child:
                module.add_module(name, new)
        return module
