"""Point memory-based adapter: aggregate the voxel memory into the current frame's features.

Per frame, for one backbone level: merge the level's voxels into the memory, query the
neighbour voxels in the ``s``-times enlarged box of the frame, aggregate them with a small
sparse block and add the result residually at the frame's voxels. The block's last layer is
zero-initialised (BN scale and shift), so an inserted, untrained adapter is the identity.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from online3d.models.adapters.memory import MERGE_RULES, PointMemory
from online3d.models.norm import FoldedWeights, RowBatchNorm1d, bn_tensors, eval_affine
from online3d.sparse import SparseConvTensor, SubMConv3d, batch_index, global_pool, make_sparse
from online3d.sparse import world_coords as grid_to_world
from online3d.sparse.gather import cpu_bf16_matmul, gemm_weight, reach_region
from online3d.sparse.kernel_map import SiteIndex, kernel_offsets

BF16_MIN_CHANNELS = 64
"""The narrowest block whose bfloat16 GEMMs pay: on this project's AVX512-BF16 CPU, at
steady state, 64- and 128-channel blocks ran 8-30 % faster in bfloat16, 16- and 32-channel
ones 7-9 % slower (the conversion and oneDNN's small-matrix path cost more than they save)."""


class MemoryAggregation(nn.Module):
    """Two 3x3x3 submanifold branches (dilation 1 and 3) + global context, merged by 1x1 + BN.

    Input and output: sparse tensors over the neighbour voxels, ``channels`` features.
    """

    def __init__(self, channels: int) -> None:
        super().__init__()
        c = channels
        self.local = SubMConv3d(c, c, 3, dilation=1)
        self.local_bn = RowBatchNorm1d(c)
        self.wide = SubMConv3d(c, c, 3, dilation=3)
        self.wide_bn = RowBatchNorm1d(c)
        self.merge = nn.Linear(3 * c, c, bias=False)
        self.merge_bn = RowBatchNorm1d(c)
        self._folded = FoldedWeights()
        self.bf16_gemm = cpu_bf16_matmul() and channels >= BF16_MIN_CHANNELS
        """True: :meth:`forward_at` runs its two kernel GEMMs (the (N, K * C) row gather times
        the (K * C, C) weights, most of its time) in bfloat16 with float32 accumulation; the
        merge stays float32. Its outputs differ from float32's by ~1e-2 of their scale
        (``tests/models/test_memory_aggregation.py``). False: float32 throughout (within 1e-5
        of :meth:`forward`). Only float32 CPU inputs take the bfloat16 path. The default is
        True where the CPU multiplies bfloat16 natively and the block is at least
        :data:`BF16_MIN_CHANNELS` wide."""
        self.zero_init()

    def zero_init(self) -> None:
        """Make the block output exactly zero (its last layer, the BN, scales by 0)."""
        nn.init.zeros_(self.merge_bn.weight)
        nn.init.zeros_(self.merge_bn.bias)

    def forward(self, x: SparseConvTensor) -> torch.Tensor:
        a = self.local_bn(self.local(x).features).relu()
        b = self.wide_bn(self.wide(x).features).relu()
        g = global_pool(x, "mean").index_select(0, batch_index(x))
        return self.merge_bn(self.merge(torch.cat([a, b, g], dim=1)))

    def forward_at(
        self,
        features: torch.Tensor,
        coords: torch.Tensor,
        sites: torch.Tensor,
        batch_size: int,
        rows: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """:meth:`forward` over the sites ``coords`` (Q, 4) ``(batch, x, y, z)`` with
        ``features`` (Q, C), read at ``sites`` (N, 4) only; in eval mode (batch norm on its
        running statistics) it equals ``forward`` at those sites, at a cost that follows N,
        not Q.

        Each batch norm is folded into the layer before it (:meth:`folded`), both branches
        read one (N, 2K) kernel map (``rows``, :meth:`kernel_rows` when not given) and one
        row gather, and the global context enters the merge as one (B, C) product instead of
        an (N, C) column block.
        """
        if self.training:
            raise RuntimeError("MemoryAggregation.forward_at is for inference (eval mode)")
        fold = self.folded(features.dtype, features.device)
        n, c = len(sites), features.shape[1]
        if rows is None:
            rows = self.kernel_rows(coords, sites)
        low = (self.bf16_gemm and features.dtype == torch.float32
               and features.device.type == "cpu")  # fmt: skip
        src = features.to(torch.bfloat16) if low else features
        padded = torch.cat([src, src.new_zeros((1, c))])
        x = padded.index_select(0, rows.reshape(-1)).view(n, -1)
        half = x.shape[1] // 2
        if low:
            a = torch.mm(x[:, :half], fold.local_bf16).float().add_(fold.local_bias).relu_()
            b = torch.mm(x[:, half:], fold.wide_bf16).float().add_(fold.wide_bias).relu_()
        else:
            a = torch.addmm(fold.local_bias, x[:, :half], fold.local).relu_()
            b = torch.addmm(fold.wide_bias, x[:, half:], fold.wide).relu_()
        if batch_size == 1:
            mean = features.sum(0, keepdim=True) / max(len(features), 1)
        else:
            pooled = features.new_zeros((batch_size, c)).index_add(0, coords[:, 0], features)
            counts = torch.bincount(coords[:, 0], minlength=batch_size).clamp_(min=1)
            mean = pooled / counts[:, None].to(pooled.dtype)
        g = torch.addmm(fold.merge_bias, mean, fold.merge_g)  # (B, C)
        out = torch.addmm(g if batch_size == 1 else g.index_select(0, sites[:, 0]), a,
                          fold.merge_a)  # fmt: skip
        return out.addmm_(b, fold.merge_b)

    def kernel_rows(self, coords: torch.Tensor, sites: torch.Tensor) -> torch.Tensor:
        """(N, 2K) rows of ``coords`` (Q, 4) that the local and then the wide branch read at
        each of ``sites`` (N, 4), Q where absent: one index of the region the sites can reach
        (the wide branch's kernel at its dilation reads farthest). It depends on the
        coordinates and :meth:`kernel_key` alone."""
        reach = int(max(self.wide.dilation))
        lo, hi = reach_region(sites, reach)
        index = SiteIndex(coords, lo, hi, margin=reach)
        offsets = torch.cat([kernel_offsets(ks, dil, device=coords.device)
                             for ks, dil in self.kernel_key()])  # fmt: skip
        return index.neighbours(sites, offsets)

    def kernel_key(self) -> tuple[tuple[tuple[int, ...], tuple[int, ...]], ...]:
        """``((kernel size, dilation) of the local branch, (...) of the wide one)``."""
        return tuple((tuple(layer.kernel_size), tuple(layer.dilation))
                     for layer in (self.local, self.wide))  # fmt: skip

    def folded(self, dtype: torch.dtype, device: torch.device) -> FoldedAggregation:
        """The inference weights of :meth:`forward_at` (eval mode): every batch norm folded
        into the layer before it, in GEMM layout; cached until one of the tensors they come
        from changes (:class:`~online3d.models.norm.FoldedWeights`)."""
        sources = [self.local.weight, self.wide.weight, self.merge.weight,
                   *bn_tensors(self.local_bn, self.wide_bn, self.merge_bn)]  # fmt: skip
        return self._folded.get(sources, dtype, device, lambda: self._fold(dtype, device))

    def _fold(self, dtype: torch.dtype, device: torch.device) -> FoldedAggregation:
        def conv(layer: SubMConv3d, bn: RowBatchNorm1d) -> tuple[torch.Tensor, torch.Tensor]:
            scale, shift = eval_affine(bn, layer.bias)
            return gemm_weight(layer.weight).double() * scale, shift

        local, local_b = conv(self.local, self.local_bn)
        wide, wide_b = conv(self.wide, self.wide_bn)
        scale, shift = eval_affine(self.merge_bn)
        w = self.merge.weight.double().t() * scale  # (3C, C)
        c = w.shape[1]
        blocks = (local, local_b, wide, wide_b, w[:c], w[c : 2 * c], w[2 * c :], shift)
        out = [t.to(device=device, dtype=dtype).contiguous() for t in blocks]
        low = [t.to(device=device, dtype=torch.bfloat16).contiguous() for t in (local, wide)]
        return FoldedAggregation(*out, *low)


@dataclass(frozen=True)
class FoldedAggregation:
    """:class:`MemoryAggregation`'s inference weights with its batch norms folded in.

    Attributes:
        local, wide: (K * C, C) GEMM weights of the two branches; ``local_bias``,
            ``wide_bias``: (C,).
        merge_a, merge_b, merge_g: (C, C) blocks of the merge for the local, wide and global
            features; ``merge_bias``: (C,).
        local_bf16, wide_bf16: ``local`` and ``wide`` in bfloat16 (rounded once from the
            float64 fold), for :attr:`MemoryAggregation.bf16_gemm`.
    """

    local: torch.Tensor
    local_bias: torch.Tensor
    wide: torch.Tensor
    wide_bias: torch.Tensor
    merge_a: torch.Tensor
    merge_b: torch.Tensor
    merge_g: torch.Tensor
    merge_bias: torch.Tensor
    local_bf16: torch.Tensor
    wide_bf16: torch.Tensor


class PointMemoryAdapter(nn.Module):
    """Adapter for one level.

    Args:
        channels: the level's feature channels.
        scale: neighbour box enlargement ``s`` (paper 2.5; must be >= 1: the box always
            holds the frame's own voxels; 1 = exactly the frame's box).
        max_voxels: memory bound N_max.
        queue_length: ``l`` (paper 50): voxels older than ``t - l + 1`` may be dequeued.
        memory_merge: merge rule of the memories it creates (:data:`MERGE_RULES`):
            ``"max"`` (paper) or ``"replace"`` (ablation without voxel max-pooling).
    """

    def __init__(
        self,
        channels: int,
        scale: float = 2.5,
        max_voxels: int = 200_000,
        queue_length: int = 50,
        memory_merge: str = "max",
    ) -> None:
        super().__init__()
        if not scale >= 1.0:
            raise ValueError(f"point adapter scale s must be >= 1, got {scale}")
        if memory_merge not in MERGE_RULES:
            raise ValueError(
                f"point adapter memory_merge must be one of {list(MERGE_RULES)}, "
                f"got {memory_merge!r}"
            )
        self.channels = channels
        self.scale = scale
        self.max_voxels = max_voxels
        self.queue_length = queue_length
        self.memory_merge = memory_merge
        self.block = MemoryAggregation(channels)
        self.read_at_frame = True
        """True (default): inference computes the block at the frame's voxels only, by a
        gather convolution over an index of the region those voxels reach (the same outputs
        within 1e-5; the cost follows the frame, not the memory). False: the block over every
        neighbour voxel, as in training. With the torch kernel maps the gather read's online
        step measured 0.93x the full block's (median per-frame ratio over a 200-keyframe
        stream, benchmarks/results/steady_runs/f06cadc_run1.json)."""

    def new_memory(self) -> PointMemory:
        return PointMemory(self.channels, self.max_voxels, self.queue_length, self.memory_merge)

    def forward(
        self,
        level: SparseConvTensor,
        origin: torch.Tensor,
        stride: int,
        memory: PointMemory,
        t: int,
    ) -> SparseConvTensor:
        """Refine ``level`` with the memory and update the memory in place.

        Args:
            level: the level's sparse features of frame t (one row per voxel).
            origin: (3,) int64 world base-voxel coordinate of grid index 0 of the frame.
            stride: the level's tensor stride (base voxels per level voxel).
            memory: this level's memory (state after t-1); updated to state t.
            t: frame step.

        Returns:
            The level with features ``f + A(N(V_t))`` at its own sites.
        """
        coords = torch.cat(
            [batch_index(level).view(-1, 1), grid_to_world(level, origin, stride)], dim=1
        )
        rows = memory.merge(coords, level.features, t)
        nb = memory.neighbours(coords, self.scale)
        if self.read_at_frame and not self.training and not torch.is_grad_enabled():
            # inference: the block read at the frame's voxels only (the same values; the cost
            # follows the frame, not the memory); voxels the memory could not keep read 0
            nb_coords = memory.coords[nb]
            key = ("kernel rows", self.scale, self.block.kernel_key())
            rows_at = memory.derived(key, coords,
                                     lambda: self.block.kernel_rows(nb_coords, coords))  # fmt: skip
            agg = self.block.forward_at(memory.features.index_select(0, nb), nb_coords, coords,
                                        level.batch_size, rows=rows_at)  # fmt: skip
            if memory.dropped_last:
                agg = torch.where((rows >= 0)[:, None], agg, torch.zeros_like(agg))
            return level.replace_feature(level.features + agg)
        # the frame's own voxels are always inside their box; map them into the neighbour set
        local = torch.full((len(memory),), -1, dtype=torch.int64, device=nb.device)
        local[nb] = torch.arange(len(nb), device=nb.device)
        # a voxel the bounded memory dropped at once has row -1: it reads nothing (not row -1)
        own = torch.where(rows >= 0, local[rows.clamp(min=0)], -1)
        nb_coords = memory.coords[nb]
        x, _ = make_sparse(
            memory.features.index_select(0, nb),
            nb_coords[:, 1:],
            batch=nb_coords[:, 0],
            batch_size=level.batch_size,
        )
        agg = self.block(x)
        if bool((own < 0).any()):  # a frame larger than the memory bound: those voxels get 0
            agg = torch.cat([agg, agg.new_zeros((1, agg.shape[1]))])
            own = torch.where(own < 0, len(agg) - 1, own)
        return level.replace_feature(level.features + agg.index_select(0, own))
