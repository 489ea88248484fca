"""Pieces of a submanifold convolution read at chosen sites only (inference).

A point memory adapter aggregates every memory voxel inside the frame's enlarged box but reads
the result at the frame's own voxels alone: ``out[o] = sum_k W[k] @ in[o + (k - centre) *
dilation]`` (absent neighbours zero) at the output sites only, as one (N, K) kernel map from a
:class:`~online3d.sparse.kernel_map.SiteIndex` of the inputs restricted to
:func:`reach_region`, one row gather and one GEMM with :func:`gemm_weight`
(:meth:`online3d.models.adapters.point_adapter.MemoryAggregation.forward_at`).
"""

from __future__ import annotations

import functools
import os

import torch


def reach_region(out_coords: torch.Tensor, reach: int) -> tuple[torch.Tensor, torch.Tensor]:
    """(3,) inclusive corners of the box of ``out_coords`` (N, 4) grown by ``reach`` voxels:
    the only input sites a kernel of that reach can read from those outputs."""
    xyz = out_coords[:, 1:].to(torch.int64)
    return xyz.min(0).values - reach, xyz.max(0).values + reach


def gemm_weight(weight: torch.Tensor, dtype: torch.dtype | None = None) -> torch.Tensor:
    """A submanifold layer's weight (C_out, k, k, k, C_in), spconv layout, as the
    (K * C_in, C_out) matrix that multiplies a row gather ``(N, K * C_in)`` of its inputs
    (kernel offset k's block of rows is ``W[k]^T``, :func:`kernel_offsets` order); a copy."""
    c_out = weight.shape[0]
    w = weight.reshape(c_out, -1, weight.shape[-1])  # (C_out, K, C_in)
    w = w.permute(1, 2, 0).reshape(-1, c_out)
    return w if dtype is None else w.to(dtype)


@functools.cache
def cpu_bf16_matmul() -> bool:
    """Whether this CPU multiplies bfloat16 matrices natively (oneDNN with AVX512-BF16 or
    AMX), so that a bfloat16 GEMM with float32 accumulation beats float32's.
    ``ONLINE3D_FP32=1`` answers False (float32 everywhere)."""
    if os.environ.get("ONLINE3D_FP32", "") not in ("", "0"):
        return False
    try:
        return bool(torch.backends.mkldnn.is_available()
                    and torch.ops.mkldnn._is_mkldnn_bf16_supported())  # fmt: skip
    except (AttributeError, RuntimeError):
        return False
