"""Defining properties of the image, 3D-to-2D and point memory adapters."""

from __future__ import annotations

import pytest
import torch

from online3d.geometry.camera import project_to_pixels
from online3d.models.adapters.image_adapter import (
    ImageMemoryAdapter,
    MemoryTo2DAdapter,
    grid_sites,
    project_memory,
)
from online3d.models.adapters.memory import PointMemory
from online3d.models.adapters.point_adapter import PointMemoryAdapter
from online3d.models.point.fusion import sample_image_features
from online3d.sparse import make_sparse


def test_image_adapter_zero_init_identity_and_r2_gradient():
    torch.manual_seed(0)
    ad = ImageMemoryAdapter(16, tau=8)
    x = torch.randn(2, 16, 5, 7)
    out, cache = ad(x, None)
    assert torch.equal(out, x)
    out.square().sum().backward()
    assert ad.r2.weight.grad.abs().sum() > 0  # R2 learns from the first step
    assert ad.r1.weight.grad.abs().sum() == 0  # ...the rest only once R2 is non-zero


def test_image_adapter_channel_shift():
    torch.manual_seed(1)
    ad = ImageMemoryAdapter(16, tau=8).eval()
    seen = []
    ad.body.register_forward_hook(lambda m, inp, out: seen.append(inp[0].detach().clone()))
    x1, x2 = torch.randn(1, 16, 4, 4), torch.randn(1, 16, 4, 4)
    _, c1 = ad(x1, None)
    k = ad.shift
    assert k == 1 and c1.shape == (1, k, 4, 4)
    assert torch.allclose(c1, ad.r1(x1)[:, :k])
    assert torch.equal(seen[0][:, :k], torch.zeros_like(c1))  # t=0: zeros shifted in
    assert torch.allclose(seen[0][:, k:], ad.r1(x1)[:, k:])
    _, c2 = ad(x2, c1)
    assert torch.equal(seen[1][:, :k], c1)  # t=1: the cache of t-1 shifted in
    assert torch.allclose(seen[1][:, k:], ad.r1(x2)[:, k:])
    assert torch.allclose(c2, ad.r1(x2)[:, :k])


def test_image_adapter_folded_inference_equals_the_layers():
    """In inference the body's batch norms are folded into its convolutions: the same output
    and cache as the layers (within 1e-5), and the fold follows a changed state."""
    torch.manual_seed(3)
    ad = ImageMemoryAdapter(16, tau=8)
    with torch.no_grad():
        for p in ad.parameters():
            p.normal_(0, 0.3)
        for bn in (ad.body[1], ad.body[4]):
            bn.running_mean.normal_(0, 0.5)
            bn.running_var.uniform_(0.2, 2.0)
    ad.eval()
    x, cache, extra = torch.randn(2, 16, 6, 7), torch.randn(2, 1, 6, 7), torch.randn(2, 8, 6, 7)
    for _ in range(2):
        with torch.no_grad():
            fast = ad(x, cache, extra)
            ad.fold_eval = False
            ref = ad(x, cache, extra)
            ad.fold_eval = True
        assert (fast[0] - ref[0]).abs().max() < 1e-5 and torch.equal(fast[1], ref[1])
        assert (ref[0] - x).abs().max() > 0.1  # the body contributes
        with torch.no_grad():  # a new state: the fold is rebuilt
            ad.body[0].weight.mul_(1.5)
            ad.body[4].running_var.mul_(2.0)


def camera(z: float = 0.0):
    K = torch.tensor([[50.0, 0, 31.5], [0, 50.0, 23.5], [0, 0, 1]])
    T = torch.eye(4)
    T[2, 3] = z
    return K, T


def _two_stream_memory(seed: int, channels: int, n: int, span: int) -> PointMemory:
    """A memory of up to ``n`` random voxels of two streams in front of :func:`camera`."""
    g = torch.Generator().manual_seed(seed)
    mem = PointMemory(channels, max_voxels=10_000)
    coords = torch.unique(
        torch.cat([torch.randint(0, 2, (n, 1), generator=g),
                   torch.randint(-span, span, (n, 2), generator=g),
                   torch.randint(5, 30, (n, 1), generator=g)], 1), dim=0)  # fmt: skip
    mem.merge(coords, torch.randn(len(coords), channels, generator=g), 0)
    return mem


def test_project_memory_matches_naive_loop():
    mem = _two_stream_memory(seed=2, channels=3, n=300, span=8)
    K, T = camera()
    Ks, Ts = K.expand(2, 3, 3), T.expand(2, 4, 4)
    sites, feats = grid_sites(project_memory(mem, 0.1, Ks, Ts, 4, (12, 16)), (12, 16))
    ref: dict = {}
    for c, f in zip(mem.coords.tolist(), mem.features, strict=True):
        centre = (torch.tensor(c[1:], dtype=torch.float32) + 0.5) * 0.1
        u, v, z = project_to_pixels(centre[None], K, T)[0].tolist()
        col, row = int((u + 0.5) // 4), int((v + 0.5) // 4)
        if z > 0.05 and 0 <= col < 16 and 0 <= row < 12:
            key = (c[0], row, col)
            ref[key] = torch.maximum(ref[key], f) if key in ref else f
    got = {tuple(s): f for s, f in zip(sites.tolist(), feats, strict=True)}
    assert got.keys() == ref.keys() and len(got) > 10
    assert sites.tolist() == sorted(sites.tolist())  # (b, row, col) order, each site once
    for k in ref:
        assert torch.allclose(got[k], ref[k])


def test_projection_is_shared_by_memories_in_one_state_and_follows_the_camera():
    """In inference the segmenter's and the detector's memory levels on one stream hold the
    same voxels (one merge plan): the projection is computed once for both, each pools its
    own features, and a moved camera or another stride is projected anew. The single-view
    path (one matrix) equals the per-voxel camera path."""
    g = torch.Generator().manual_seed(4)
    xy = torch.randint(-8, 8, (300, 2), generator=g)
    z = torch.randint(5, 30, (300, 1), generator=g)
    coords = torch.unique(torch.cat([torch.zeros(300, 1, dtype=torch.int64), xy, z], 1), dim=0)
    K, T = camera()
    T2 = T.clone()
    T2[0, 3] = 0.3
    with torch.no_grad():
        a, b = PointMemory(3, 10_000), PointMemory(5, 10_000)
        a.merge(coords, torch.randn(len(coords), 3, generator=g), 0)
        b.merge(coords, torch.randn(len(coords), 5, generator=g), 0)
        assert a.coords is b.coords  # the shared plan
        calls = []
        import online3d.models.adapters.image_adapter as ia

        real = ia._projection
        ia._projection = lambda *args: calls.append(1) or real(*args)
        try:
            ga = project_memory(a, 0.1, K[None], T[None], 4, (12, 16))
            gb = project_memory(b, 0.1, K[None], T[None], 4, (12, 16))
            assert len(calls) == 1
            moved = project_memory(b, 0.1, K[None], T2[None], 4, (12, 16))
            coarse = project_memory(b, 0.1, K[None], T[None], 8, (6, 8))
            assert len(calls) == 3
        finally:
            ia._projection = real
    with torch.enable_grad():  # the uncached path, per-voxel cameras (batch of 2, item 0)
        ref_a = project_memory(a, 0.1, K.expand(2, 3, 3), T.expand(2, 4, 4), 4, (12, 16))
        ref_b = project_memory(b, 0.1, K.expand(2, 3, 3), T.expand(2, 4, 4), 4, (12, 16))
        ref_moved = project_memory(b, 0.1, K.expand(2, 3, 3), T2.expand(2, 4, 4), 4, (12, 16))
    cells = 12 * 16
    for got, ref in ((ga, ref_a), (gb, ref_b), (moved, ref_moved)):
        assert torch.equal(got[1], ref[1][:cells]) and int(got[1].sum()) > 10
        assert torch.equal(got[0], ref[0][:cells])
    assert not torch.equal(moved[1], gb[1])
    assert coarse[0].shape == (6 * 8, 5)


def test_to2d_adapter_is_zero_at_init_and_local_when_trained():
    mem = PointMemory(4, max_voxels=100)
    mem.merge(torch.tensor([[0, 0, 0, 20]]), torch.ones(1, 4), 0)  # on the optical axis
    K, T = camera()
    ad = MemoryTo2DAdapter(4, 6).eval()
    out = ad(mem, 0.1, K[None], T[None], 4, (12, 16), 1)
    assert out.shape == (1, 6, 12, 16) and out.abs().max() == 0
    torch.nn.init.ones_(ad.bn2.weight)
    torch.nn.init.ones_(ad.bn2.bias)
    out = ad(mem, 0.1, K[None], T[None], 4, (12, 16), 1)
    nz = torch.nonzero(out.abs().sum(1)[0])
    u, v, _ = project_to_pixels(torch.tensor([[0.05, 0.05, 2.05]]), K, T)[0].tolist()
    assert nz.tolist() == [[int((v + 0.5) // 4), int((u + 0.5) // 4)]]


def test_to2d_dense_inference_equals_the_sparse_layers():
    """Inference runs the 3D-to-2D adapter's submanifold convolutions as dense masked 3x3
    convolutions with the batch norms folded in: the same map as the sparse layers (two
    images, pixels on the borders), and the folded weights follow a changed state."""
    mem = _two_stream_memory(seed=5, channels=6, n=400, span=9)
    K, T = camera()
    Ks, Ts = K.expand(2, 3, 3), T.expand(2, 4, 4)
    torch.manual_seed(1)
    ad = MemoryTo2DAdapter(6, 5)
    for _ in range(2):  # twice: the folded weights must follow the new state
        with torch.no_grad():
            for p in ad.parameters():
                p.normal_(0, 0.4)
            for bn in (ad.bn1, ad.bn2):
                bn.running_mean.normal_(0, 0.5)
                bn.running_var.uniform_(0.3, 2.0)
        ad.eval()
        outs = []
        for dense in (True, False):
            ad.dense_eval = dense
            with torch.no_grad():
                outs.append(ad(mem, 0.1, Ks, Ts, 4, (12, 16), 2))
        fast, sparse = outs
        assert fast.shape == sparse.shape == (2, 5, 12, 16)
        assert (fast - sparse).abs().max() < 1e-5
        assert sparse.abs().max() > 0.1 and bool((sparse == 0).any())
        edge = sparse[:, :, [0, -1]].abs().sum() + sparse[:, :, :, [0, -1]].abs().sum()
        assert edge > 0  # the borders are exercised


def test_point_adapter_zero_init_and_memory_update():
    torch.manual_seed(3)
    ad = PointMemoryAdapter(8, max_voxels=1000).eval()
    mem = ad.new_memory()
    g = torch.Generator().manual_seed(4)
    wv = torch.unique(torch.randint(-5, 5, (80, 3), generator=g), dim=0)
    f = torch.randn(len(wv), 8, generator=g)
    x, origin = make_sparse(f, wv)
    y = ad(x, origin, 2, mem, 0)
    assert torch.equal(y.features, f)
    assert len(mem) == len(wv)
    # a trained block reads the memory: changing an old voxel changes the output
    torch.nn.init.ones_(ad.block.merge_bn.weight)
    y1 = ad(x, origin, 2, mem, 1)
    mem.features = mem.features.clone()
    mem.features[0] += 10.0
    mem2 = ad.new_memory()
    mem2.load_state_dict(mem.state_dict())
    y2 = ad(x, origin, 2, mem2, 2)
    assert not torch.allclose(y1.features, y2.features)


@pytest.mark.parametrize("inference", [False, True])
def test_point_adapter_voxels_dropped_by_the_memory_bound_read_nothing(inference: bool):
    """A frame with more voxels than ``max_voxels``: the voxels the memory could not keep get
    a zero aggregate (their own features back), not another voxel's memory; in inference
    (no autograd: the block read at the frame's voxels) too."""
    torch.manual_seed(5)
    ad = PointMemoryAdapter(4, max_voxels=5).eval()
    torch.nn.init.ones_(ad.block.merge_bn.weight)  # a trained block: non-zero aggregates
    torch.nn.init.constant_(ad.block.merge_bn.bias, 0.5)
    mem = ad.new_memory()
    wv = torch.tensor([[i, 0, 0] for i in range(8)])
    f = torch.randn(8, 4)
    x, origin = make_sparse(f, wv)
    with torch.set_grad_enabled(not inference):
        y = ad(x, origin, 1, mem, 0)
    assert len(mem) == 5
    kept = {tuple(c) for c in mem.coords[:, 1:].tolist()}
    grid = (x.indices[:, 1:].long() + origin).tolist()
    dropped = torch.tensor([tuple(c) not in kept for c in grid])
    assert int(dropped.sum()) == 3
    assert torch.equal(y.features[dropped], x.features[dropped])
    assert (y.features[~dropped] - x.features[~dropped]).abs().min() > 0


def test_fusion_point_receives_its_pixel_feature():
    torch.manual_seed(5)
    fmap = torch.randn(2, 4, 6, 8)
    K, T = camera()
    # points that project exactly onto pixel centres (u, v) at stride 1 and stride 2
    pix = torch.tensor([[3.0, 2.0], [7.0, 5.0], [0.0, 0.0]])
    z = 2.0
    pts = torch.stack([(pix[:, 0] - K[0, 2]) * z / K[0, 0], (pix[:, 1] - K[1, 2]) * z / K[1, 1],
                       torch.full((3,), z)], 1)  # fmt: skip
    uv = project_to_pixels(pts, K, T)[:, :2]
    assert torch.allclose(uv, pix, atol=1e-4)
    batch = torch.tensor([0, 1, 1])
    s1 = sample_image_features(fmap, uv, batch, stride=1)
    for i, (u, v) in enumerate(pix.long().tolist()):
        assert torch.allclose(s1[i], fmap[batch[i], :, v, u], atol=1e-5)
    # stride 2: feature cell (row 1, col 1) covers pixels 2..3; its centre is pixel 2.5
    fmap2 = torch.randn(1, 4, 3, 4)
    centre = torch.tensor([[2.5, 2.5], [6.5, 4.5]])
    s2 = sample_image_features(fmap2, centre, torch.zeros(2, dtype=torch.long), stride=2)
    assert torch.allclose(s2[0], fmap2[0, :, 1, 1], atol=1e-5)
    assert torch.allclose(s2[1], fmap2[0, :, 2, 3], atol=1e-5)


def test_inference_image_sampling_equals_grid_sample():
    """Without autograd the fusion reads four row gathers instead of grid_sample: the same
    values (within 1e-5) inside, on and beyond the image border, for two images."""
    g = torch.Generator().manual_seed(0)
    fmap = torch.randn(2, 8, 30, 40, generator=g)
    uv = torch.cat([torch.rand(600, 1, generator=g) * 200 - 20,
                    torch.rand(600, 1, generator=g) * 150 - 15], 1)  # fmt: skip
    batch = torch.randint(0, 2, (600,), generator=g)
    with torch.no_grad():
        fast = sample_image_features(fmap, uv, batch, stride=4)
    ref = sample_image_features(fmap.clone().requires_grad_(True), uv, batch, stride=4)
    assert ref.requires_grad  # the reference took grid_sample's path
    assert torch.allclose(fast, ref.detach(), atol=1e-5)
    outside = (uv[:, 0] < -3) | (uv[:, 0] > 162) | (uv[:, 1] < -3) | (uv[:, 1] > 122)
    assert outside.any() and fast[outside].abs().max() == 0
