"""CPU path == plain spconv on CUDA (same weights), for every layer type we use.

Needs a CUDA device and the CUDA build of spconv; skipped visibly (``-ra``) elsewhere.
"""

from __future__ import annotations

import pytest
import torch

from online3d.sparse import (
    SparseConv3d,
    SparseConvTensor,
    SparseConvTranspose3d,
    SparseInverseConv3d,
    SubMConv3d,
)

pytestmark = [
    pytest.mark.gpu,
    pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device"),
]


def sites(n: int = 3000, size: int = 40) -> torch.Tensor:
    g = torch.Generator().manual_seed(0)
    c = torch.unique(torch.randint(0, size, (n, 3), generator=g), dim=0)
    return torch.cat([torch.zeros(len(c), 1, dtype=torch.long), c], 1).int().contiguous()


@pytest.mark.parametrize("dilation", [1, 3])
def test_subm_and_strided_and_inverse_match_cuda(dilation):
    idx = sites()
    f = torch.randn(len(idx), 16)
    layers = [SubMConv3d(16, 16, 3, dilation=dilation), SparseConv3d(16, 16, 2, 2, indice_key="d"),
              SparseInverseConv3d(16, 16, 2, indice_key="d")]  # fmt: skip

    def run(device: str) -> tuple[torch.Tensor, torch.Tensor]:
        x = SparseConvTensor(f.to(device), idx.to(device), [40, 40, 40], 1)
        mods = [m.to(device) for m in layers]
        y = mods[2](mods[1](mods[0](x)))
        return y.features.cpu(), y.indices.cpu()

    a, ia = run("cpu")
    b, ib = run("cuda")
    order_a, order_b = ia.long().tolist(), ib.long().tolist()
    rows_b = {tuple(r): i for i, r in enumerate(order_b)}
    perm = torch.tensor([rows_b[tuple(r)] for r in order_a])
    assert torch.allclose(a, b[perm], atol=1e-3, rtol=1e-3)


def test_generative_transpose_matches_cuda():
    idx = sites(300, 10)
    f = torch.randn(len(idx), 8)
    layer = SparseConvTranspose3d(8, 4, 2, 2)
    outs = []
    for dev in ("cpu", "cuda"):
        y = layer.to(dev)(SparseConvTensor(f.to(dev), idx.to(dev), [10, 10, 10], 1))
        key = y.indices.cpu().long()
        order = torch.argsort((key[:, 1] * 64 + key[:, 2]) * 64 + key[:, 3])
        outs.append(y.features.cpu()[order])
    assert torch.allclose(outs[0], outs[1], atol=1e-3, rtol=1e-3)
