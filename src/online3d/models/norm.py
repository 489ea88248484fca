"""Batch norm over the rows (sites) of a sparse feature matrix that also takes one row.

An adapter's input can shrink to a single site in training (one clip per process, the first
frame, a coarse level, or a memory that projects onto one feature pixel); ``nn.BatchNorm1d``
raises there because one row has no batch variance. :class:`RowBatchNorm1d` normalises such
an input with the running statistics instead (and leaves them as they are). Parameters and
buffers are those of ``nn.BatchNorm1d``, so checkpoints load either way.
"""

from __future__ import annotations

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
