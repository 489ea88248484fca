"""Site lookups and submanifold kernel maps in torch against spconv's maps and a dict."""

from __future__ import annotations

import pytest
import torch
from spconv.core import ConvAlgo
from spconv.pytorch import ops

from online3d.sparse import SparseConvTensor, SubMConv3d, cpu_conv
from online3d.sparse.kernel_map import SiteIndex, kernel_offsets, submanifold_table

DENSE, SORTED = 1 << 23, 1  # dense_cells forcing either mode


def sites(seed: int, n: int = 500, size: int = 12, batch: int = 3, low: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    rows = []
    for b in range(batch):
        c = torch.unique(torch.randint(low, size, (n, 3), generator=g), dim=0)
        rows.append(torch.cat([torch.full((len(c), 1), b), c], 1))
    return torch.cat(rows).to(torch.int32).contiguous()


@pytest.mark.parametrize("cells", [DENSE, SORTED])
@pytest.mark.parametrize("dilation", [1, 2, 3])
def test_submanifold_table_equals_spconv_map(cells, dilation):
    idx = sites(0)
    _, pairs, num = ops.get_indice_pairs(idx, 3, [12, 12, 12], ConvAlgo.Native, [3, 3, 3],
                                         [1, 1, 1], [1, 1, 1], [dilation] * 3, [0, 0, 0],
                                         True, False)  # fmt: skip
    ref, scatter = cpu_conv.kernel_tables(pairs, num, len(idx), len(idx), True, False)
    assert scatter is None  # a submanifold map's scatter table is its mirrored gather table
    index = SiteIndex(idx, margin=dilation, dense_cells=cells)
    assert index.dense == (cells == DENSE)
    assert torch.equal(submanifold_table(idx, 3, dilation, index=index), ref)
    # the general lookup (no margin: bounds tested per query) gives the same table
    plain = SiteIndex(idx, dense_cells=cells)
    assert torch.equal(submanifold_table(idx, 3, dilation, index=plain), ref)


@pytest.mark.parametrize("cells", [DENSE, SORTED])
def test_rows_with_a_region_match_a_dict(cells):
    coords = sites(1, n=300, size=20, batch=2, low=-10).long()
    lo, hi = torch.tensor([-4, -3, -10]), torch.tensor([5, 2, 0])
    index = SiteIndex(coords, lo, hi, dense_cells=cells)
    table = {tuple(c): i for i, c in enumerate(coords.tolist())}
    g = torch.Generator().manual_seed(2)
    queries = torch.cat([torch.randint(0, 3, (400, 1), generator=g),
                         torch.randint(-14, 14, (400, 3), generator=g)], 1)  # fmt: skip
    got = index.rows(queries).tolist()
    for q, r in zip(queries.tolist(), got, strict=True):
        inside = all(lo[d] <= q[1 + d] <= hi[d] for d in range(3))
        expect = table.get(tuple(q), len(coords)) if inside else len(coords)
        assert r == expect
    # (N, K) neighbours of outputs inside and outside the indexed box
    off = kernel_offsets(3, 2)
    nb = index.neighbours(queries[:50], off)
    assert torch.equal(nb, index.rows(queries[:50, None, :] + off[None]))


def test_empty_sets_and_even_kernels():
    empty = SiteIndex(torch.zeros((0, 4), dtype=torch.int64))
    assert empty.rows(torch.zeros((3, 4), dtype=torch.int64)).tolist() == [0, 0, 0]
    none_inside = SiteIndex(sites(3).long(), torch.tensor([50, 50, 50]), torch.tensor([60] * 3))
    assert set(none_inside.rows(sites(3)[:10]).tolist()) == {none_inside.size}
    with pytest.raises(ValueError, match="odd"):
        kernel_offsets(2, 1)


def test_layer_output_and_gradients_equal_with_either_map(monkeypatch):
    """The torch map and spconv's give bitwise the same layer, forward and backward (the
    backward reads the mirrored gather table instead of a scatter table)."""
    idx = sites(4, n=400, size=10, batch=2)
    layer = SubMConv3d(5, 7, 3, dilation=2, bias=True).double()
    built = []  # the torch map must really be the one used when the flag is on

    def counted(*args, **kwargs):  # noqa: ANN002, ANN003, ANN202
        built.append(True)
        return submanifold_table(*args, **kwargs)

    monkeypatch.setattr(cpu_conv, "submanifold_table", counted)
    results = []
    for flag in (False, True):
        monkeypatch.setattr(cpu_conv, "USE_TORCH_SUBM_MAPS", flag)
        cpu_conv.clear_shared_maps()  # a map of the other kind must not be reused
        f = torch.randn(len(idx), 5, generator=torch.Generator().manual_seed(5),
                        dtype=torch.float64, requires_grad=True)  # fmt: skip
        layer.zero_grad()
        y = layer(SparseConvTensor(f, idx, [10, 10, 10], 2))
        (y.features * torch.arange(7.0, dtype=torch.float64)).sum().backward()
        results.append((y.features.detach(), f.grad, layer.weight.grad.clone()))
        assert len(built) == int(flag)  # spconv's map without the flag, ours with it
    for a, b in zip(*results, strict=True):
        assert torch.equal(a, b)
