"""A submanifold convolution read at chosen sites only (inference).

A point memory adapter aggregates every memory voxel inside the frame's enlarged box but reads
the result at the frame's own voxels alone. :func:`submanifold_at` computes a
:class:`~online3d.sparse.SubMConv3d`'s output at given output sites from a set of input sites
(``out[o] = sum_k W[k] @ in[o + (k - centre) * dilation]``, absent neighbours zero), so the
cost follows the sites read, not the memory: one (N, K) kernel map from a
:class:`~online3d.sparse.kernel_map.SiteIndex` of the inputs (which may index only the region
the output sites can reach), one row gather and one GEMM.
"""

from __future__ import annotations

import torch

from online3d.sparse.kernel_map import SiteIndex, kernel_offsets


def reach_region(out_coords: torch.Tensor, reach: int) -> tuple[torch.Tensor, torch.Tensor]:
    """(3,) inclusive corners of the box of ``out_coords`` (N, 4) grown by ``reach`` voxels:
    the only input sites a kernel of that reach can read from those outputs."""
    xyz = out_coords[:, 1:].to(torch.int64)
    return xyz.min(0).values - reach, xyz.max(0).values + reach


def submanifold_at(
    weight: torch.Tensor,
    dilation: int,
    features: torch.Tensor,
    index: SiteIndex,
    out_coords: torch.Tensor,
) -> torch.Tensor:
    """A 3D submanifold convolution's output at ``out_coords`` (no bias).

    Args:
        weight: (C_out, k, k, k, C_in) spconv layout (:class:`~online3d.sparse.SubMConv3d`).
        dilation: the layer's dilation.
        features: (Q, C_in) features of the input sites of ``index``.
        index: the input sites (``index.size == Q``); it may index only a region that holds
            every site the outputs read.
        out_coords: (N, 4) int64 ``(batch, x, y, z)`` output sites (input sites or not).

    Returns:
        (N, C_out), equal to the layer's output over all input sites read at ``out_coords``
        where those are input sites.
    """
    k = weight.shape[1]
    offsets = kernel_offsets(k, dilation, device=out_coords.device)
    rows = index.neighbours(out_coords, offsets)  # (N, K), Q where absent
    padded = torch.cat([features, features.new_zeros((1, features.shape[1]))])
    return padded.index_select(0, rows.reshape(-1)).view(len(rows), -1) @ gemm_weight(
        weight, features.dtype
    )


def gemm_weight(weight: torch.Tensor, dtype: torch.dtype | None = None) -> torch.Tensor:
    """A submanifold layer's weight (C_out, k, k, k, C_in), spconv layout, as the
    (K * C_in, C_out) matrix that multiplies a row gather ``(N, K * C_in)`` of its inputs
    (kernel offset k's block of rows is ``W[k]^T``, :func:`kernel_offsets` order); a copy."""
    c_out = weight.shape[0]
    w = weight.reshape(c_out, -1, weight.shape[-1])  # (C_out, K, C_in)
    w = w.permute(1, 2, 0).reshape(-1, c_out)
    return w if dtype is None else w.to(dtype)
