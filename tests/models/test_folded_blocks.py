"""The sparse blocks' folded inference path (batch norms folded into the convolutions,
online3d.models.point.blocks) against the layers it replaces."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from online3d.models.point import blocks
from online3d.models.point.minkunet import MinkUNet, MinkUNetConfig
from online3d.models.point.sparse_resnet import SparseResNet, sparse_resnet_small_config
from online3d.sparse import SparseConvTensor, make_sparse


def _random_statistics(model: nn.Module, seed: int) -> None:
    """Batch norms with running statistics and affine parameters far from the identity."""
    g = torch.Generator().manual_seed(seed)
    for m in model.modules():
        if isinstance(m, nn.BatchNorm1d):
            c = m.num_features
            m.running_mean.copy_(torch.randn(c, generator=g) * 0.5)
            m.running_var.copy_(torch.rand(c, generator=g) * 2 + 0.1)
            m.weight.data.copy_(torch.randn(c, generator=g))
            m.bias.data.copy_(torch.randn(c, generator=g) * 0.3)


def _input(seed: int, n: int = 1500, span: int = 30):
    g = torch.Generator().manual_seed(seed)
    vox = torch.unique(torch.randint(-span, span, (n, 3), generator=g), dim=0)
    batch = torch.randint(0, 2, (len(vox),), generator=g)
    x, _ = make_sparse(torch.rand(len(vox), 3, generator=g), vox, batch=batch, batch_size=2)
    return x


def _both(model: nn.Module, x, monkeypatch: pytest.MonkeyPatch):
    with torch.no_grad():
        monkeypatch.setattr(blocks, "FOLD_BATCH_NORMS", False)
        plain = model(x)
        monkeypatch.setattr(blocks, "FOLD_BATCH_NORMS", True)
        folded = model(x)
    return plain, folded


@pytest.mark.parametrize("seed", [0, 1])
def test_folded_minkunet_equals_the_unfolded_layers(seed: int, monkeypatch) -> None:
    torch.manual_seed(seed)
    cfg = MinkUNetConfig(stem_channels=8, encoder_channels=(8, 16, 32, 32),
                         encoder_blocks=(1, 1, 2, 1), decoder_channels=(32, 16, 16, 16),
                         decoder_blocks=(1, 1, 1, 1), stem_kernel=3)  # fmt: skip
    model = MinkUNet(cfg).eval()
    _random_statistics(model, seed)
    plain, folded = _both(model, _input(seed), monkeypatch)
    assert torch.equal(plain.indices, folded.indices)
    scale = plain.features.abs().max()
    assert float((plain.features - folded.features).abs().max()) <= 1e-5 * float(scale)
    assert float(plain.features.abs().max()) > 0.1  # the comparison is not of zeros


def test_folded_sparse_resnet_follows_a_changed_statistic(monkeypatch) -> None:
    torch.manual_seed(2)
    model = SparseResNet(sparse_resnet_small_config(3, 8)).eval()
    _random_statistics(model, 2)
    x = _input(2)
    for _ in range(2):  # the second round after a statistic changed in place
        plain, folded = _both(model, x, monkeypatch)
        for p, f in zip(plain, folded, strict=True):
            assert torch.equal(p.indices, f.indices)
            tol = 1e-5 * float(p.features.abs().max())
            assert float((p.features - f.features).abs().max()) <= tol
        bn = next(m for m in model.modules() if isinstance(m, nn.BatchNorm1d))
        bn.running_var.mul_(3.0)  # the folded cache must see this


def test_training_and_autograd_do_not_fold(monkeypatch) -> None:
    model = SparseResNet(sparse_resnet_small_config(3, 8))
    x = _input(3)
    calls = []
    real = blocks._conv
    monkeypatch.setattr(blocks, "_conv", lambda *a: calls.append(1) or real(*a))
    model.train()(x)
    model.eval()(x)  # autograd on: the unfolded layers (a gradient may be asked for)
    assert calls == []
    with torch.no_grad():
        model(x)
    assert calls


def test_folded_detector_head_with_transposed_convs(monkeypatch) -> None:
    from online3d.config import detector_small_config, replace
    from online3d.factory.models import build_detector
    from online3d.sparse import SparseConvTranspose3d

    torch.manual_seed(4)
    model = build_detector(replace(detector_small_config(width=8), image=None)).eval()
    assert any(isinstance(m, SparseConvTranspose3d) for m in model.head.modules())
    _random_statistics(model, 4)
    x = _input(4, n=2500)
    with torch.no_grad():
        monkeypatch.setattr(blocks, "FOLD_BATCH_NORMS", False)
        plain = model.head(model.backbone(x), torch.zeros(3), 0.04)
        monkeypatch.setattr(blocks, "FOLD_BATCH_NORMS", True)
        folded = model.head(model.backbone(x), torch.zeros(3), 0.04)
    for p, f in zip(plain, folded, strict=True):
        assert torch.equal(p.coords, f.coords)
        for name in ("cls_logits", "centerness", "distances"):
            a, b = getattr(p, name), getattr(f, name)
            assert float((a - b).abs().max()) <= 1e-5 * max(1.0, float(a.abs().max()))


def test_shared_kernel_maps_equal_fresh_ones(monkeypatch) -> None:
    """Two backbones on the same sites reuse each other's kernel maps in inference
    (cpu_conv.SHARE_KERNEL_MAPS), with the outputs of maps built afresh; equal sums of
    different sites (rows permuted) do not share."""
    from online3d.sparse import cpu_conv

    torch.manual_seed(5)
    a = SparseResNet(sparse_resnet_small_config(3, 8)).eval()
    b = SparseResNet(sparse_resnet_small_config(3, 8)).eval()
    x = _input(5, n=2500)
    built = []
    real = cpu_conv._new_map
    monkeypatch.setattr(cpu_conv, "_new_map", lambda *args: built.append(1) or real(*args))
    with torch.no_grad():
        monkeypatch.setattr(cpu_conv, "SHARE_KERNEL_MAPS", False)
        fresh = [a(x), b(x)]
        n_fresh = len(built)
        cpu_conv.clear_shared_maps()
        monkeypatch.setattr(cpu_conv, "SHARE_KERNEL_MAPS", True)
        built.clear()
        shared = [a(x), b(x)]
        assert len(built) == n_fresh // 2  # the second backbone built none
        perm = torch.randperm(len(x.indices), generator=torch.Generator().manual_seed(0))
        y = SparseConvTensor(x.features[perm], x.indices[perm].contiguous(), x.spatial_shape,
                             x.batch_size)  # fmt: skip
        built.clear()
        permuted = a(y)
        assert len(built) == n_fresh // 2  # same sum of sites, other order: maps of its own
    for fr, sh in zip(fresh, shared, strict=True):
        for p, q in zip(fr, sh, strict=True):
            assert torch.equal(p.indices, q.indices) and torch.equal(p.features, q.features)
    with torch.no_grad():
        monkeypatch.setattr(cpu_conv, "SHARE_KERNEL_MAPS", False)
        reference = a(y)
    for p, q in zip(reference, permuted, strict=True):
        assert torch.equal(p.indices, q.indices) and torch.equal(p.features, q.features)


def test_shared_kernel_maps_in_training_give_the_same_gradients(monkeypatch) -> None:
    """A MinkUNet training step (train-mode norms, autograd) with shared kernel maps builds
    fewer maps (the decoder's stride-1 map is the stem's) and gives bitwise the outputs and
    parameter gradients of maps built afresh."""
    from online3d.sparse import cpu_conv

    torch.manual_seed(6)
    net = MinkUNet(MinkUNetConfig(3, 8, (8, 16, 16, 16), (1, 1, 1, 1), (16, 16, 8, 8),
                                  (1, 1, 1, 1), 3)).train()  # fmt: skip
    x = _input(6, n=2500)
    built = []
    real = cpu_conv._new_map
    monkeypatch.setattr(cpu_conv, "_new_map", lambda *args: built.append(1) or real(*args))
    runs = []
    for share in (False, True):
        monkeypatch.setattr(cpu_conv, "SHARE_KERNEL_MAPS", share)
        cpu_conv.clear_shared_maps()
        built.clear()
        net.zero_grad()
        out = net(x)
        out.features.square().mean().backward()
        runs.append((len(built), [out.features.detach()],
                     [p.grad.clone() for p in net.parameters()]))  # fmt: skip
    (n_fresh, out_fresh, grad_fresh), (n_shared, out_shared, grad_shared) = runs
    assert 0 < n_shared < n_fresh
    for a, b in zip(out_shared, out_fresh, strict=True):
        assert torch.equal(a, b)
    for a, b in zip(grad_shared, grad_fresh, strict=True):
        assert torch.equal(a, b)
