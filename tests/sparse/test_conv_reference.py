"""Every sparse op we use against dense torch convolution at the active sites, fwd and bwd."""

from __future__ import annotations

import subprocess
import sys
import textwrap

import pytest
import torch
import torch.nn.functional as F

from online3d.sparse import (
    SparseConv3d,
    SparseConvTensor,
    SparseConvTranspose3d,
    SparseInverseConv3d,
    SubMConv2d,
    SubMConv3d,
    global_pool,
    max_pool,
)

TOL = {torch.float64: 1e-10, torch.float32: 1e-4}


def random_sites(n: int, size: int, ndim: int, batch_size: int = 2, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    rows = []
    for b in range(batch_size):
        c = torch.unique(torch.randint(0, size, (n, ndim), generator=g), dim=0)
        rows.append(torch.cat([torch.full((len(c), 1), b), c], 1))
    return torch.cat(rows).to(torch.int32).contiguous()


def densify(idx: torch.Tensor, f: torch.Tensor, size: int, batch_size: int) -> torch.Tensor:
    ndim = idx.shape[1] - 1
    out = f.new_zeros((batch_size, f.shape[1]) + (size,) * ndim)
    cols = [idx[:, 0].long(), slice(None)] + [idx[:, d].long() for d in range(1, ndim + 1)]
    # advanced indexing with a slice in the middle puts the channel axis last
    out[tuple(cols)] = f
    return out


def at_sites(dense: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    ndim = idx.shape[1] - 1
    cols = [idx[:, 0].long(), slice(None)] + [idx[:, d].long() for d in range(1, ndim + 1)]
    return dense[tuple(cols)]


def dense_weight(w: torch.Tensor) -> torch.Tensor:
    """spconv (O, k.., I) -> torch conv (O, I, k..)."""
    nd = w.ndim - 2
    return w.permute(0, nd + 1, *range(1, nd + 1))


def dense_weight_t(w: torch.Tensor) -> torch.Tensor:
    """spconv (O, k.., I) -> torch conv_transpose (I, O, k..)."""
    nd = w.ndim - 2
    return w.permute(nd + 1, 0, *range(1, nd + 1))


def compare(sparse_fn, dense_fn, layer, idx, size, batch_size, dtype, channels):
    g = torch.Generator().manual_seed(1)
    f = torch.randn(len(idx), channels, generator=g, dtype=dtype, requires_grad=True)
    layer = layer.to(dtype)
    x = SparseConvTensor(f, idx, [size] * (idx.shape[1] - 1), batch_size)
    y = sparse_fn(layer, x)
    go = torch.randn(y.features.shape, generator=g, dtype=dtype)
    (y.features * go).sum().backward()
    gf, gw = f.grad.clone(), layer.weight.grad.clone()

    fd = f.detach().clone()
    dense_in = densify(idx, fd, size, batch_size).requires_grad_(True)
    w = layer.weight.detach().clone().requires_grad_(True)
    dense_out = dense_fn(dense_in, w)
    ref = at_sites(dense_out, y.indices)
    (ref * go).sum().backward()
    tol = TOL[dtype]
    assert torch.allclose(y.features, ref, atol=tol, rtol=tol), (y.features - ref).abs().max()
    assert torch.allclose(gf, at_sites(dense_in.grad, idx), atol=tol, rtol=tol)
    assert torch.allclose(gw, w.grad, atol=tol * 10, rtol=tol)
    return y


DTYPES = [torch.float64, torch.float32]


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("kernel,dilation", [(3, 1), (3, 3), (1, 1)])
def test_subm3d_matches_dense(dtype, kernel, dilation):
    idx = random_sites(120, 8, 3)
    layer = SubMConv3d(4, 5, kernel, dilation=dilation)
    pad = dilation * (kernel // 2)
    y = compare(
        lambda m, x: m(x),
        lambda d, w: F.conv3d(d, dense_weight(w), padding=pad, dilation=dilation),
        layer, idx, 8, 2, dtype, 4,
    )  # fmt: skip
    assert torch.equal(y.indices, idx)


@pytest.mark.parametrize("dtype", DTYPES)
def test_subm2d_matches_dense(dtype):
    idx = random_sites(40, 9, 2)
    layer = SubMConv2d(3, 6, 3)
    compare(
        lambda m, x: m(x), lambda d, w: F.conv2d(d, dense_weight(w), padding=1), layer, idx, 9, 2,
        dtype, 3,
    )  # fmt: skip


@pytest.mark.parametrize("dtype", DTYPES)
def test_strided_conv_matches_dense_and_sites(dtype):
    idx = random_sites(150, 8, 3)
    layer = SparseConv3d(4, 6, 2, 2, indice_key="d")
    y = compare(
        lambda m, x: m(x), lambda d, w: F.conv3d(d, dense_weight(w), stride=2), layer, idx, 8, 2,
        dtype, 4,
    )  # fmt: skip
    expect = torch.unique(torch.cat([idx[:, :1], idx[:, 1:] // 2], 1), dim=0)
    got = torch.unique(y.indices, dim=0)
    assert torch.equal(expect, got)


@pytest.mark.parametrize("dtype", DTYPES)
def test_inverse_conv_matches_dense_transposed(dtype):
    idx = random_sites(150, 8, 3)
    down = SparseConv3d(4, 6, 2, 2, indice_key="d").to(dtype)
    x0 = SparseConvTensor(torch.randn(len(idx), 4, dtype=dtype), idx, [8, 8, 8], 2)
    coarse = down(x0)
    up = SparseInverseConv3d(6, 3, 2, indice_key="d")

    def run(m, x):
        # feed the coarse features through the inverse layer of the recorded map
        return m(coarse.replace_feature(x.features))

    def dense(d, w):
        return F.conv_transpose3d(d, dense_weight_t(w), stride=2)

    y = compare(run, dense, up, coarse.indices, 4, 2, dtype, 6)
    assert torch.equal(y.indices, idx)


@pytest.mark.parametrize("dtype", DTYPES)
def test_generative_transposed_conv_matches_dense(dtype):
    idx = random_sites(20, 4, 3)
    layer = SparseConvTranspose3d(4, 3, 2, 2)
    y = compare(
        lambda m, x: m(x), lambda d, w: F.conv_transpose3d(d, dense_weight_t(w), stride=2),
        layer, idx, 4, 2, dtype, 4,
    )  # fmt: skip
    assert len(y.indices) == 8 * len(idx)
    assert y.spatial_shape == [8, 8, 8]


def test_pooling_handles_negative_values_and_batches():
    idx = random_sites(50, 6, 3, batch_size=2)
    f = -torch.rand(len(idx), 3) - 1.0  # all negative: spconv's CPU max pool clamps at 0
    x = SparseConvTensor(f, idx, [6, 6, 6], 2)
    g_max = global_pool(x, "max")
    g_mean = global_pool(x, "mean")
    for b in range(2):
        sel = idx[:, 0] == b
        assert torch.allclose(g_max[b], f[sel].max(0).values)
        assert torch.allclose(g_mean[b], f[sel].mean(0))
    p = max_pool(x, 2)
    for row, site in zip(p.features, p.indices, strict=True):
        sel = (idx[:, 0] == site[0]) & ((idx[:, 1:] // 2) == site[1:]).all(1)
        assert torch.allclose(row, f[sel].max(0).values)
    assert (p.features < 0).all()


def test_non_contiguous_indices_are_fixed():
    idx = random_sites(100, 8, 3, batch_size=1)
    nc = idx.t().contiguous().t()  # same values, column-major like torch.nonzero
    assert not nc.is_contiguous()
    layer = SubMConv3d(2, 2, 3)
    f = torch.randn(len(idx), 2)
    a = layer(SparseConvTensor(f, idx, [8] * 3, 1)).features
    b = layer(SparseConvTensor(f, nc, [8] * 3, 1)).features
    assert torch.equal(a, b)


DETERMINISM_SCRIPT = textwrap.dedent(
    """
    import hashlib, torch
    torch.set_num_threads(2)
    from online3d.sparse import SubMConv3d, SparseConv3d, SparseInverseConv3d, SparseConvTensor
    torch.manual_seed(0)
    n = 40000
    u = torch.rand(n, 2) * 3
    z = torch.zeros(n)
    pts = torch.cat([torch.stack([u[:, 0], u[:, 1], z], 1), torch.stack([u[:, 0], z, u[:, 1]], 1)])
    c = torch.unique((pts / 0.04).long(), dim=0)
    idx = torch.cat([torch.zeros(len(c), 1, dtype=torch.long), c], 1).int().contiguous()
    f = torch.randn(len(c), 32, requires_grad=True)
    a, d, u_ = SubMConv3d(32, 32, 3), SparseConv3d(32, 32, 2, 2, indice_key="k"), None
    up = SparseInverseConv3d(32, 32, 2, indice_key="k")
    x = SparseConvTensor(f, idx, [128] * 3, 1)
    y = up(d(a(x)))
    y.features.square().sum().backward()
    h = hashlib.sha256()
    for t in (y.features, f.grad, a.weight.grad, d.weight.grad, up.weight.grad):
        h.update(t.detach().numpy().tobytes())
    print(h.hexdigest())
    """
)


def test_two_threads_bitwise_deterministic():
    outs = {
        subprocess.run(
            [sys.executable, "-c", DETERMINISM_SCRIPT], capture_output=True, text=True, check=True
        ).stdout.strip()
        for _ in range(2)
    }
    assert len(outs) == 1 and len(next(iter(outs))) == 64


def test_chunked_gather_equals_one_block(monkeypatch):
    """The memory-bounded path (many chunks of output rows) computes the same values and
    gradients as one gathered block."""
    import online3d.sparse.cpu_conv as conv

    idx = random_sites(150, 8, 3)
    layer = SubMConv3d(4, 6, 3).double()
    f0 = torch.randn(len(idx), 4, dtype=torch.float64, generator=torch.Generator().manual_seed(3))

    def run():
        f = f0.clone().requires_grad_(True)
        layer.zero_grad()
        y = layer(SparseConvTensor(f, idx, [8] * 3, 2))
        y.features.square().sum().backward()
        return y.features.detach(), f.grad, layer.weight.grad.clone()

    whole = run()
    monkeypatch.setattr(conv, "_GATHER_BUDGET", 4 * 27 * 7)  # 7 rows per chunk
    chunked = run()
    for a, b in zip(whole, chunked, strict=True):
        assert torch.allclose(a, b, atol=1e-12)


@pytest.mark.parametrize("kernel", [3, 1])
def test_autocast_bf16_conv_matches_the_fp32_dense_reference(kernel):
    """Under CPU autocast (train.amp bf16) the sparse GEMMs run in bfloat16 forward and
    backward; the fp32 parameters get fp32 gradients close to the dense fp32 result."""
    idx = random_sites(120, 8, 3)
    layer = SubMConv3d(8, 6, kernel, bias=True)
    g = torch.Generator().manual_seed(1)
    f = torch.randn(len(idx), 8, generator=g, requires_grad=True)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        y = layer(SparseConvTensor(f, idx, [8] * 3, 2))
    assert y.features.dtype == torch.bfloat16
    go = torch.randn(y.features.shape, generator=g)
    (y.features.float() * go).sum().backward()
    assert layer.weight.grad.dtype == torch.float32 and f.grad.dtype == torch.float32

    dense_in = densify(idx, f.detach(), 8, 2).requires_grad_(True)
    w = layer.weight.detach().clone().requires_grad_(True)
    ref = at_sites(F.conv3d(dense_in, dense_weight(w), padding=kernel // 2), idx)
    ref = ref + layer.bias.detach()
    (ref * go).sum().backward()
    scale = ref.abs().max()
    assert (y.features.float() - ref).abs().max() < 0.02 * scale  # bf16: 8 mantissa bits
    assert (f.grad - at_sites(dense_in.grad, idx)).abs().max() < 0.02 * f.grad.abs().max()
    assert (layer.weight.grad - w.grad).abs().max() < 0.02 * w.grad.abs().max()
    assert not torch.equal(y.features.float(), ref)  # it did run in bfloat16
