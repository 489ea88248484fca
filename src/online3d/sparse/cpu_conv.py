"""online3d's CPU sparse convolution: spconv's kernel maps, gathers and GEMMs, no scatter.

spconv's own CPU gather / scatter kernel races with more than one OpenMP thread (DESIGN.md
section 5, trap 3). Here the kernel map (``spconv.pytorch.ops.get_indice_pairs``, native
algorithm) becomes two dense neighbour tables (output -> input and input -> output per offset,
cached with the map), and the forward pass and both gradients are one row gather and one GEMM
each (chunked to bound memory). No scatter-add anywhere, so the result is bitwise the same for
any number of threads. The layer's weight keeps spconv's layout ``(C_out, *kernel, C_in)``.

This module imports spconv; :mod:`online3d.sparse.conv` imports it on the first CPU forward,
so a GPU-only install with spconv-triton never needs it.
"""

from __future__ import annotations

from collections import OrderedDict
from typing import Any

import torch

from online3d.sparse._patch import patch_spconv
from online3d.sparse.kernel_map import submanifold_table

try:
    from spconv.core import ConvAlgo
    from spconv.pytorch import ops
    from spconv.pytorch.core import IndiceData
except ImportError as e:  # pragma: no cover - spconv is a dependency of the CPU install
    raise ImportError(
        "online3d's CPU sparse convolution needs spconv (its kernel maps): pip install "
        "spconv==2.3.8, or move the model to a GPU"
    ) from e

patch_spconv()


USE_TORCH_SUBM_MAPS = True
"""3D submanifold layers (odd kernels) build their kernel map in torch
(:func:`~online3d.sparse.kernel_map.submanifold_table`: a dense index volume, the same table
as spconv's map, without converting spconv's pair format); False: spconv's
``get_indice_pairs``."""

_GATHER_BUDGET = 1 << 19
"""Largest gathered block (elements) one chunk of :func:`_gather_gemm` materialises."""


def kernel_tables(
    pairs: torch.Tensor,
    pair_num: torch.Tensor,
    num_in: int,
    num_out: int,
    subm: bool,
    inverse: bool,
) -> tuple[torch.Tensor, torch.Tensor | None]:
    """Dense neighbour tables of a kernel map, for both directions of the convolution.

    Every (output site, offset) of a sparse convolution reads at most one input site and
    every (input site, offset) feeds at most one output site, so a kernel map is two tables.

    Args:
        pairs: (2, K, P) int32 spconv pair table (row 0 input, row 1 output of the *forward*
            layer); pair_num: (K,) valid pairs per offset.
        num_in / num_out: sites on each side of *this* layer.
        subm: spconv's submanifold layout (first half of the offsets stored, centre implicit;
            offset ``K-1-k`` is offset ``k`` with the rows swapped).
        inverse: read the map backwards (an inverse conv onto the strided layer's input).

    Returns:
        ``gather (num_out, K)`` int64: input row read by each output at each offset, and
        ``scatter (num_in, K)`` int64: output row fed by each input at each offset; a missing
        entry holds ``num_in`` (resp. ``num_out``), the row of an appended zero. A submanifold
        map returns ``scatter=None``: it is ``gather`` read at the mirrored offsets.
    """
    kvol, width = pairs.shape[1], pairs.shape[2]
    src_row, dst_row = (1, 0) if inverse else (0, 1)
    gather = torch.full((num_out, kvol), num_in, dtype=torch.int64)
    valid = torch.arange(width).view(1, -1) < pair_num.view(-1, 1).long()  # (K, P)
    k = torch.arange(kvol).view(-1, 1).expand(-1, width)[valid]
    src = pairs[src_row][valid].long()
    dst = pairs[dst_row][valid].long()
    gather[dst, k] = src
    if subm:
        gather[:, kvol // 2] = torch.arange(num_in, dtype=torch.int64)
        gather[src, kvol - 1 - k] = dst  # the mirrored offset K-1-k, stored implicitly
        return gather, None
    scatter = torch.full((num_in, kvol), num_out, dtype=torch.int64)
    scatter[src, k] = dst
    return gather, scatter


def _gather_gemm(
    features: torch.Tensor,
    table: torch.Tensor,
    weight: torch.Tensor,
    bias: torch.Tensor | None = None,
) -> torch.Tensor:
    """``out[o] = sum_k weight[k] @ features[table[o, k]] (+ bias)`` as gathers and one GEMM
    per chunk.

    Args:
        features: (N, C_in); a zero row is appended for the missing entries (``table == N``).
        table: (M, K) int64 rows into ``features`` (or N).
        weight: (K * C_in, C_out).
        bias: optional (C_out,), added inside the GEMM.

    Returns:
        (M, C_out).
    """
    padded = torch.cat([features, features.new_zeros((1, features.shape[1]))])
    m, kvol = table.shape
    width = kvol * features.shape[1]
    step = max(1, _GATHER_BUDGET // max(width, 1))

    def product(rows: torch.Tensor, out: torch.Tensor | None = None) -> torch.Tensor:
        g = padded.index_select(0, rows.reshape(-1)).view(-1, width)
        if bias is None:
            return torch.mm(g, weight, out=out) if out is not None else g @ weight
        return torch.addmm(bias, g, weight, out=out) if out is not None else torch.addmm(
            bias, g, weight)

    if m <= step:
        return product(table)
    out = features.new_empty((m, weight.shape[1]))
    for a in range(0, m, step):
        rows = table[a : a + step]
        product(rows, out[a : a + len(rows)])
    return out


def _gathered_t_mm(features: torch.Tensor, table: torch.Tensor, grad: torch.Tensor) -> torch.Tensor:
    """``sum_o features[table[o]]^T grad[o]``: (K * C_in, C_out), chunked like
    :func:`_gather_gemm`."""
    padded = torch.cat([features, features.new_zeros((1, features.shape[1]))])
    m, kvol = table.shape
    width = kvol * features.shape[1]
    step = max(1, _GATHER_BUDGET // max(width, 1))
    total = grad.new_zeros((width, grad.shape[1]))
    for a in range(0, m, step):
        rows = table[a : a + step]
        g = padded.index_select(0, rows.reshape(-1)).view(-1, width)
        total += g.t() @ grad[a : a + len(rows)]
    return total


class _TableConv(torch.autograd.Function):
    """Sparse convolution over neighbour tables; forward and both gradients are gathers and
    GEMMs (no scatter-add), so they are deterministic for any thread count. A submanifold
    layer passes ``scatter=None``: its scatter table is the gather table read at the mirrored
    offsets (``scatter[i, k] = gather[i, K-1-k]``), built in the backward pass only."""

    @staticmethod
    def forward(  # type: ignore[override]
        ctx: torch.autograd.function.FunctionCtx,
        features: torch.Tensor,
        weight: torch.Tensor,
        gather: torch.Tensor,
        scatter: torch.Tensor | None,
    ) -> torch.Tensor:
        c_out, kvol, c_in = weight.shape
        ctx.mirrored = scatter is None
        ctx.save_for_backward(features, weight, gather, gather if scatter is None else scatter)
        return _gather_gemm(features, gather, weight.permute(1, 2, 0).reshape(kvol * c_in, c_out))

    @staticmethod
    def backward(  # type: ignore[override]
        ctx: torch.autograd.function.FunctionCtx, grad_out: torch.Tensor
    ) -> tuple[torch.Tensor | None, ...]:
        features, weight, gather, scatter = ctx.saved_tensors
        c_out, kvol, c_in = weight.shape
        grad_out = grad_out.contiguous()
        grad_features = grad_weight = None
        if ctx.needs_input_grad[0]:
            if ctx.mirrored:
                scatter = gather.flip(1)
            w_t = weight.permute(1, 0, 2).reshape(kvol * c_out, c_in)
            grad_features = _gather_gemm(grad_out, scatter, w_t)
        if ctx.needs_input_grad[1]:
            gw = _gathered_t_mm(features, gather, grad_out)  # (K * C_in, C_out)
            grad_weight = gw.view(kvol, c_in, c_out).permute(2, 0, 1).contiguous()
        return grad_features, grad_weight, None, None


def _cached_tables(
    datas: IndiceData,
    pairs: torch.Tensor,
    pair_num: torch.Tensor,
    num_in: int,
    num_out: int,
    subm: bool,
    inverse: bool,
) -> tuple[torch.Tensor, torch.Tensor | None]:
    """:func:`kernel_tables`, kept on spconv's kernel-map record (every layer has one: its
    own, one found by ``indice_key``, or a shared one)."""
    key = "_online3d_tables_inverse" if inverse else "_online3d_tables"
    cached = getattr(datas, key, None)
    if cached is not None and cached[0].shape == (num_out, pairs.shape[1]):
        return cached
    tables = kernel_tables(pairs, pair_num, num_in, num_out, subm, inverse)
    setattr(datas, key, tables)
    return tables


def gemm_weight(m: Any, weight: torch.Tensor | None = None) -> torch.Tensor:
    """(K * C_in, C_out) GEMM layout of layer ``m``'s weight (or of ``weight``, spconv's
    layout ``(C_out, *kernel, C_in)`` of that layer): what :func:`cpu_conv_forward`
    multiplies by, and what its ``gemm`` argument takes."""
    w = m.weight if weight is None else weight
    w = w.reshape(m.out_channels, -1, m.in_channels)
    return w.permute(1, 2, 0).reshape(-1, m.out_channels)


SHARE_KERNEL_MAPS = True
"""A kernel map is looked up by its input sites and the layer's geometry before it is built
(maps hold indices only, no autograd history, so training shares them too): in inference the
segmenter's and the detector's backbones voxelise the same frame at the same size (their stem,
strided and submanifold maps are the same); in both, a decoder's stride-1 map is the stem's
and a detection head's level maps are the backbone's (the detector's stage 2 built 16 % fewer
maps, the same losses). False builds every map (the tests compare both)."""

_SHARED_ENTRIES = 32
_SHARED: OrderedDict[tuple, Any] = OrderedDict()
_FINGERPRINT = torch.tensor([0x2545F491, 0x9E3779B9, 0x7F4A7C15, 0x632BE5AB, 0x1B873593],
                            dtype=torch.int64)  # fmt: skip


def clear_shared_maps() -> None:
    """Drop the kernel maps kept for reuse (:data:`SHARE_KERNEL_MAPS`)."""
    _SHARED.clear()


def _new_map(m: Any, indices: torch.Tensor, spatial_shape: Any, batch_size: int) -> Any:
    """The kernel map of layer ``m`` on ``indices`` as spconv's ``IndiceData`` record (a
    torch-built submanifold map carries its gather table as ``_online3d_tables``)."""
    geometry = {"algo": ConvAlgo.Native, "ksize": m.kernel_size, "stride": m.stride,
                "padding": m.padding, "dilation": m.dilation}  # fmt: skip
    if (
        USE_TORCH_SUBM_MAPS
        and m.subm
        and indices.shape[1] == 4
        and all(k % 2 for k in m.kernel_size)
    ):
        gather = submanifold_table(indices, tuple(m.kernel_size), tuple(m.dilation))
        pairs = torch.zeros((2, gather.shape[1], 0), dtype=torch.int32)
        pair_num = torch.zeros((gather.shape[1],), dtype=torch.int32)
        datas = IndiceData(indices, indices, pairs, pair_num, spatial_shape, spatial_shape,
                           is_subm=True, **geometry)  # fmt: skip
        datas._online3d_tables = (gather, None)  # type: ignore[attr-defined]
        return datas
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
        indices, batch_size, spatial_shape, ConvAlgo.Native, m.kernel_size, m.stride,
        m.padding, m.dilation, m.output_padding, m.subm, m.transposed,
    )  # fmt: skip
    return IndiceData(out_ids, indices, pairs, pair_num, spatial_shape, out_shape,
                      is_subm=m.subm, **geometry)  # fmt: skip


def _shared_map(m: Any, indices: torch.Tensor, spatial_shape: Any, batch_size: int) -> Any:
    """:func:`_new_map`, or the same map built earlier for equal input sites and layer
    geometry (:data:`SHARE_KERNEL_MAPS`; the last :data:`_SHARED_ENTRIES` maps)."""
    if not SHARE_KERNEL_MAPS:
        return _new_map(m, indices, spatial_shape, batch_size)
    fingerprint = int((indices.to(torch.int64) * _FINGERPRINT[: indices.shape[1]]).sum())
    key = (bool(m.subm), bool(m.transposed), tuple(m.kernel_size), tuple(m.stride),
           tuple(m.padding), tuple(m.dilation), tuple(m.output_padding),
           tuple(int(v) for v in spatial_shape), int(batch_size), tuple(indices.shape),
           fingerprint)  # fmt: skip
    hit = _SHARED.get(key)
    if hit is not None and torch.equal(hit.indices, indices):  # the sum can collide: compare
        _SHARED[key] = _SHARED.pop(key, hit)  # the newest again (another thread may drop it)
        return hit
    datas = _new_map(m, indices, spatial_shape, batch_size)
    _SHARED[key] = datas
    while len(_SHARED) > _SHARED_ENTRIES:
        try:
            _SHARED.popitem(last=False)
        except KeyError:  # emptied by another thread meanwhile
            break
    return datas


def cpu_conv_forward(
    m: Any, x: Any, gemm: torch.Tensor | None = None, bias: torch.Tensor | None = None
) -> Any:
    """One sparse convolution layer ``m`` (any backend's class, spconv's attributes) on a
    CPU sparse tensor ``x``; returns a tensor of ``x``'s type.

    ``gemm`` ((K * C_in, C_out), :func:`gemm_weight`'s layout) and ``bias`` ((C_out,)), when
    given, replace the layer's weight and bias, without autograd: the inference path of a
    layer whose batch norm is folded into them (:mod:`online3d.models.point.blocks`); the
    kernel map is the layer's own either way."""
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
    # under autocast (train.amp) the GEMMs run in its dtype, forward and backward alike
    dtype = torch.get_autocast_dtype("cpu") if torch.is_autocast_enabled("cpu") else None
    if dtype is not None:
        features = features.to(dtype)
    if gemm is None:
        weight = m.weight.reshape(m.out_channels, -1, m.in_channels).to(features.dtype)
        bias = None if m.bias is None else m.bias.to(features.dtype)
    else:
        gemm, bias = gemm.to(features.dtype), None if bias is None else bias.to(features.dtype)
    out_tensor = x.shadow_copy()
    if m.conv1x1:
        if gemm is not None:
            out = features @ gemm if bias is None else torch.addmm(bias, features, gemm)
        else:
            out = features @ weight[:, 0, :].t()
            if bias is not None:
                out = out + bias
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
        datas = _shared_map(m, indices, spatial_shape, x.batch_size)
        if m.indice_key is not None:
            indice_dict[m.indice_key] = datas
        out_ids, pairs, pair_num = datas.out_indices, datas.indice_pairs, datas.indice_pair_num
        out_shape = datas.out_spatial_shape
    num_out = int(out_ids.shape[0])
    tables = _cached_tables(
        datas, pairs, pair_num, int(features.shape[0]), num_out, m.subm, m.inverse
    )
    if gemm is not None:
        out = _gather_gemm(features.contiguous(), tables[0], gemm, bias)
    else:
        with torch.autocast("cpu", enabled=False):  # the inputs already have one dtype
            out = _TableConv.apply(features.contiguous(), weight, *tables)
        if bias is not None:
            out = out + bias
    out_tensor = out_tensor.replace_feature(out)
    out_tensor.indices = out_ids.contiguous()
    out_tensor.indice_dict = indice_dict
    out_tensor.spatial_shape = [int(v) for v in out_shape]
    return out_tensor
