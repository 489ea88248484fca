"""Sparse convolutions over spconv 2.3.8, correct and deterministic on the CPU.

On CUDA every layer is plain spconv. On the CPU, spconv's own gather / scatter kernel races
with more than one OpenMP thread (DESIGN.md section 5, trap 3), so the layers here keep
spconv's kernel maps (``spconv.pytorch.ops.get_indice_pairs``, native algorithm) and its
weight layout (``(C_out, *kernel, C_in)``), but compute the convolution with torch
``index_select`` / ``mm`` / ``index_add_``. Both paths share parameters, so a checkpoint
trained on one device runs on the other.

Layer semantics (identical to spconv):
- ``SubMConv3d`` / ``SubMConv2d``: submanifold, output sites = input sites;
  ``out[o] += W[k] @ in[o + (k - centre) * dilation]``.
- ``SparseConv3d``: strided; with kernel 2 / stride 2 output site ``o`` gathers input sites
  ``2 o + k`` (``k`` in ``{0, 1}^3``).
- ``SparseInverseConv3d``: the exact inverse map of the strided layer with the same
  ``indice_key`` (output sites = that layer's input sites).
- ``SparseConvTranspose3d``: generative transposed conv, output sites ``s * i + k``.
"""

from __future__ import annotations

import numpy as np
import spconv.pytorch as spconv
import torch
from spconv.core import ConvAlgo
from spconv.pytorch import ops
from spconv.pytorch.core import IndiceData

from online3d.sparse._patch import patch_spconv

patch_spconv()

SparseConvTensor = spconv.SparseConvTensor


def _gather_mm_scatter(
    features: torch.Tensor,
    weight: torch.Tensor,
    pairs: torch.Tensor,
    pair_num: torch.Tensor,
    num_out: int,
    subm: bool,
    inverse: bool,
) -> torch.Tensor:
    """Convolution over a kernel map.

    Args:
        features: (N_in, C_in) input features.
        weight: (C_out, K, C_in) weights, K = kernel volume.
        pairs: (2, K, P) int32 spconv pair table: row 0 input site, row 1 output site of the
            *forward* layer.
        pair_num: (K,) number of valid pairs per kernel offset.
        num_out: number of output sites.
        subm: spconv stores submanifold maps for the first half of the offsets only; the
            centre is the identity and offset ``K-1-k`` is offset ``k`` with rows swapped.
        inverse: use the map backwards (input row 1, output row 0), as an inverse conv.

    Returns:
        (num_out, C_out) output features.
    """
    c_out, kvol, _ = weight.shape
    counts = pair_num.tolist()
    src_row, dst_row = (1, 0) if inverse else (0, 1)
    if subm:
        out = features @ weight[:, kvol // 2, :].t()  # centre offset: identity map
    else:
        out = features.new_zeros((num_out, c_out))
    # One in-place index_add_ per offset: measured faster on CPU than a single large
    # scatter of the concatenated products, and deterministic (serial accumulation order).
    for k in range(kvol):
        n = counts[k]
        if n == 0:
            continue
        src = pairs[src_row, k, :n].long()
        dst = pairs[dst_row, k, :n].long()
        out.index_add_(0, dst, features.index_select(0, src) @ weight[:, k, :].t())
        if subm:  # spconv stores the mirrored offset K-1-k implicitly
            out.index_add_(0, src, features.index_select(0, dst) @ weight[:, kvol - 1 - k, :].t())
    return out


class _CpuConvMixin:
    """Replaces spconv's CPU compute with :func:`_gather_mm_scatter`; CUDA is untouched."""

    def forward(self, input: SparseConvTensor) -> SparseConvTensor:  # noqa: A002
        if input.features.is_cuda:
            return super().forward(input)  # type: ignore[misc]
        return _cpu_conv_forward(self, input)


def _cpu_conv_forward(m: spconv.SparseConvolution, x: SparseConvTensor) -> SparseConvTensor:
    features = x.features
    if features.shape[1] != m.in_channels:
        raise ValueError(
            f"{type(m).__name__}: input has {features.shape[1]} channels, layer expects "
            f"{m.in_channels}"
        )
    indices = x.indices
    if indices.dtype != torch.int32 or not indices.is_contiguous():
        indices = indices.to(torch.int32).contiguous()  # trap 1: spconv needs this layout
    spatial_shape = x.spatial_shape
    weight = m.weight.reshape(m.out_channels, -1, m.in_channels)
    out_tensor = x.shadow_copy()
    if m.conv1x1:
        out = features @ weight[:, 0, :].t()
        if m.bias is not None:
            out = out + m.bias
        out_tensor = out_tensor.replace_feature(out)
        out_tensor.indices = indices
        return out_tensor

    indice_dict = x.indice_dict.copy()
    datas = x.find_indice_pair(m.indice_key) if m.indice_key is not None else None
    if m.inverse:
        if datas is None:
            raise KeyError(
                f"SparseInverseConv with indice_key {m.indice_key!r}: no strided layer with this "
                "key ran on this tensor's history"
            )
        out_ids, pairs, pair_num = datas.indices, datas.indice_pairs, datas.indice_pair_num
        out_shape = datas.spatial_shape
    elif datas is not None:
        if not m.subm:
            raise ValueError(f"indice_key {m.indice_key!r} is reused by a non-submanifold layer")
        out_ids, pairs, pair_num = datas.out_indices, datas.indice_pairs, datas.indice_pair_num
        out_shape = spatial_shape
    else:
        if m.subm:
            out_shape = spatial_shape
        elif m.transposed:
            out_shape = ops.get_deconv_output_size(
                spatial_shape, m.kernel_size, m.stride, m.padding, m.dilation, m.output_padding
            )
        else:
            out_shape = ops.get_conv_output_size(
                spatial_shape, m.kernel_size, m.stride, m.padding, m.dilation
            )
        out_ids, pairs, pair_num = ops.get_indice_pairs(
            indices,
            x.batch_size,
            spatial_shape,
            ConvAlgo.Native,
            m.kernel_size,
            m.stride,
            m.padding,
            m.dilation,
            m.output_padding,
            m.subm,
            m.transposed,
        )
        if m.indice_key is not None:
            indice_dict[m.indice_key] = IndiceData(
                out_ids,
                indices,
                pairs,
                pair_num,
                spatial_shape,
                out_shape,
                is_subm=m.subm,
                algo=ConvAlgo.Native,
                ksize=m.kernel_size,
                stride=m.stride,
                padding=m.padding,
                dilation=m.dilation,
            )
    out = _gather_mm_scatter(
        features.contiguous(), weight, pairs, pair_num, int(out_ids.shape[0]), m.subm, m.inverse
    )
    if m.bias is not None:
        out = out + m.bias
    out_tensor = out_tensor.replace_feature(out)
    out_tensor.indices = out_ids.contiguous()
    out_tensor.indice_dict = indice_dict
    out_tensor.spatial_shape = [int(v) for v in out_shape]
    return out_tensor


class SubMConv3d(_CpuConvMixin, spconv.SubMConv3d):
    """Submanifold 3D conv, ``(C_in -> C_out)``, kernel ``k``, optional dilation."""

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        kernel_size: int = 3,
        dilation: int = 1,
        bias: bool = False,
        indice_key: str | None = None,
    ) -> None:
        super().__init__(
            in_channels, out_channels, kernel_size, dilation=dilation, bias=bias,
            indice_key=indice_key,
        )  # fmt: skip


class SubMConv2d(_CpuConvMixin, spconv.SubMConv2d):
    """Submanifold 2D conv (used by the 3D-to-2D adapter on projected memory)."""

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        kernel_size: int = 3,
        dilation: int = 1,
        bias: bool = False,
        indice_key: str | None = None,
    ) -> None:
        super().__init__(
            in_channels, out_channels, kernel_size, dilation=dilation, bias=bias,
            indice_key=indice_key,
        )  # fmt: skip


class SparseConv3d(_CpuConvMixin, spconv.SparseConv3d):
    """Strided (down-sampling) 3D conv; pass ``indice_key`` to allow an inverse layer."""

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        kernel_size: int = 2,
        stride: int = 2,
        bias: bool = False,
        indice_key: str | None = None,
    ) -> None:
        super().__init__(
            in_channels, out_channels, kernel_size, stride=stride, bias=bias,
            indice_key=indice_key,
        )  # fmt: skip


class SparseInverseConv3d(_CpuConvMixin, spconv.SparseInverseConv3d):
    """Up-sampling onto the input sites of the strided layer with the same ``indice_key``."""

    def __init__(
        self, in_channels: int, out_channels: int, kernel_size: int, indice_key: str,
        bias: bool = False,
    ) -> None:  # fmt: skip
        super().__init__(in_channels, out_channels, kernel_size, indice_key=indice_key, bias=bias)


class SparseConvTranspose3d(_CpuConvMixin, spconv.SparseConvTranspose3d):
    """Generative transposed 3D conv: each input site spawns ``kernel^3`` output sites."""

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        kernel_size: int = 2,
        stride: int = 2,
        bias: bool = False,
        indice_key: str | None = None,
    ) -> None:
        super().__init__(
            in_channels, out_channels, kernel_size, stride=stride, bias=bias,
            indice_key=indice_key,
        )  # fmt: skip


def kernel_volume(kernel_size: int, ndim: int = 3) -> int:
    return int(np.prod([kernel_size] * ndim))
