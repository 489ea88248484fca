"""The point adapter's block read at chosen sites (inference) against the block itself."""

from __future__ import annotations

import pytest
import torch

from online3d.models.adapters.point_adapter import MemoryAggregation
from online3d.sparse import make_sparse
from online3d.sparse.gather import cpu_bf16_matmul, gemm_weight
from online3d.sparse.kernel_map import SiteIndex, kernel_offsets


def _sites(n: int, batch: int, side: int, seed: int) -> torch.Tensor:
    """(n, 4) unique (batch, x, y, z) sites in a side^3 cube per batch item."""
    g = torch.Generator().manual_seed(seed)
    cells = torch.randperm(batch * side**3, generator=g)[:n]
    b, rest = cells // side**3, cells % side**3
    return torch.stack([b, rest // side**2, (rest // side) % side, rest % side], 1)


def _random_block(c: int, seed: int) -> MemoryAggregation:
    torch.manual_seed(seed)
    block = MemoryAggregation(c)
    with torch.no_grad():
        for p in block.parameters():
            p.normal_(0, 0.3)
        for bn in (block.local_bn, block.wide_bn, block.merge_bn):
            bn.running_mean.normal_(0, 0.5)
            bn.running_var.uniform_(0.2, 2.0)
    block.bf16_gemm = False  # float32: the exact comparisons below
    return block.eval()


def _case(c: int, n: int, side: int, seeds: tuple[int, int], every: int):
    """A random ``c``-channel block, ``n`` sites of one stream in a ``side`` cube, random
    features and every ``every``-th site to read at."""
    block = _random_block(c, seed=seeds[0])
    coords = _sites(n, 1, side, seed=seeds[1])
    return block, coords, torch.randn(len(coords), c), torch.arange(0, len(coords), every)


def _reference(block: MemoryAggregation, feats, coords, batch: int, at) -> torch.Tensor:
    """The block over every site (spconv path), read at the rows ``at``."""
    x, _ = make_sparse(feats, coords[:, 1:], batch=coords[:, 0], batch_size=batch)
    return block(x)[at]


@pytest.mark.parametrize("batch", [1, 2])
def test_forward_at_equals_the_block_at_the_sites(batch: int) -> None:
    block = _random_block(8, seed=batch)
    coords = _sites(600, batch, 12, seed=3)
    feats = torch.randn(len(coords), 8)
    at = torch.randperm(len(coords))[:150].sort().values
    with torch.no_grad():
        ref = _reference(block, feats, coords, batch, at)
        got = block.forward_at(feats, coords, coords[at], batch)
    assert got.shape == ref.shape
    assert (got - ref).abs().max() < 1e-5
    assert ref.abs().max() > 0.1  # the comparison is not between zeros


def test_forward_at_follows_changed_weights_and_statistics() -> None:
    """The folded weights are cached; a new state, an in-place step and new running
    statistics each rebuild them."""
    block, coords, feats, at = _case(8, 400, 10, seeds=(5, 4), every=3)
    with torch.no_grad():
        first = block.forward_at(feats, coords, coords[at], 1)
        block.load_state_dict(_random_block(8, seed=6).state_dict())
        assert (block.forward_at(feats, coords, coords[at], 1)
                - _reference(block, feats, coords, 1, at)).abs().max() < 1e-5  # fmt: skip
        block.local.weight.mul_(2.0)
        block.merge_bn.running_var.mul_(3.0)
        after = block.forward_at(feats, coords, coords[at], 1)
        ref = _reference(block, feats, coords, 1, at)
    assert (after - ref).abs().max() < 1e-5
    assert (after - first).abs().max() > 1e-3


def test_forward_at_refuses_training_mode() -> None:
    block = _random_block(4, seed=0).train()
    coords = _sites(50, 1, 6, seed=1)
    with pytest.raises(RuntimeError, match="inference"):
        block.forward_at(torch.randn(50, 4), coords, coords, 1)


def test_gathered_kernel_map_times_gemm_weight_equals_a_naive_loop() -> None:
    """The inference read's pieces: a region-restricted index's kernel map, one row gather
    and :func:`gemm_weight` give out[o] = sum_k W[k] @ in[o + offset_k] over present
    neighbours, at sites that are inputs and sites that are not."""
    torch.manual_seed(0)
    coords = _sites(300, 1, 9, seed=7)
    feats = torch.randn(len(coords), 5, dtype=torch.float64)
    weight = torch.randn(4, 3, 3, 3, 5, dtype=torch.float64)
    outs = torch.cat([coords[:40], torch.tensor([[0, 4, 4, 4], [0, 0, 8, 1]])])
    outs = torch.unique(outs, dim=0)
    lo, hi = outs[:, 1:].min(0).values - 2, outs[:, 1:].max(0).values + 2
    index = SiteIndex(coords, lo, hi, margin=2)
    offsets = kernel_offsets(3, 2)
    padded = torch.cat([feats, feats.new_zeros((1, 5))])
    got = padded[index.neighbours(outs, offsets).reshape(-1)].view(len(outs), -1) @ gemm_weight(
        weight
    )
    row = {tuple(c.tolist()): i for i, c in enumerate(coords)}
    w = weight.reshape(4, 27, 5)
    ref = torch.zeros(len(outs), 4, dtype=torch.float64)
    for n, o in enumerate(outs):
        for k, off in enumerate(offsets):
            i = row.get(tuple((o + off).tolist()))
            if i is not None:
                ref[n] += w[:, k] @ feats[i]
    assert torch.allclose(got, ref, atol=1e-10)


def test_kernel_offsets_are_built_once_per_kernel() -> None:
    a, b = kernel_offsets(3, 2), kernel_offsets((3, 3, 3), (2, 2, 2))
    assert a is b
    assert kernel_offsets(3, 1) is not a
    assert a.shape == (27, 4) and int(a[:, 1:].abs().max()) == 2


@pytest.mark.skipif(not cpu_bf16_matmul(), reason="this CPU has no native bfloat16 GEMM")
def test_bf16_gemms_stay_close_to_float32() -> None:
    """With ``bf16_gemm`` the two kernel GEMMs run in bfloat16 (float32 accumulation): the
    outputs move, but by about bfloat16's rounding (2^-8) of their scale, not more."""
    block, coords, feats, at = _case(16, 900, 14, seeds=(7, 8), every=2)
    with torch.no_grad():
        exact = block.forward_at(feats, coords, coords[at], 1)
        block.bf16_gemm = True
        low = block.forward_at(feats, coords, coords[at], 1)
    assert low.dtype == torch.float32
    err = (low - exact).abs().max() / exact.abs().max()
    assert 0 < err < 2e-2
