"""Batch norms folded into the image networks' convolutions (online3d.models.image.layers.conv_bn):
the folded path against the two layers it replaces, and where it must not fold."""

from __future__ import annotations

import pytest
import torch

from online3d.models.image import layers
from online3d.models.image.fpn import build_resnet_fpn
from online3d.models.image.resnet import build_resnet
from online3d.models.image.unet import build_resnet_unet


def _outputs(model: torch.nn.Module, x: torch.Tensor) -> list[torch.Tensor]:
    out = model(x)
    return list(out) if isinstance(out, list | tuple) else [out]


def _unfolded(model, x, monkeypatch) -> list[torch.Tensor]:
    monkeypatch.setattr(layers, "FOLD_BATCH_NORMS", False)
    try:
        return _outputs(model, x)
    finally:
        monkeypatch.setattr(layers, "FOLD_BATCH_NORMS", True)


def _close(a: torch.Tensor, b: torch.Tensor) -> None:
    """Equal within float32 rounding at the scale of the reference."""
    assert a.shape == b.shape
    assert float((a - b).abs().max()) <= 1e-5 * float(b.abs().max()) + 1e-6


def _counting_batch_norms(monkeypatch) -> list[int]:
    """A counter of batch-norm forwards (a folded pair runs none)."""
    calls = [0]
    forward = torch.nn.BatchNorm2d.forward

    def counted(self, x):
        calls[0] += 1
        return forward(self, x)

    monkeypatch.setattr(torch.nn.BatchNorm2d, "forward", counted)
    return calls


@pytest.mark.parametrize(
    "build",
    [
        lambda: build_resnet(18, width=8),
        lambda: build_resnet(50, width=4),  # Bottleneck blocks
        lambda: build_resnet_unet(18, width=8, out_channels=16),
        lambda: build_resnet_fpn(18, width=8, out_channels=16),
    ],
    ids=["resnet18", "resnet50", "unet", "fpn"],
)
def test_folded_inference_equals_the_layers(build, monkeypatch, randomise_bn):
    torch.manual_seed(0)
    model = build().eval()
    randomise_bn(model, torch.Generator().manual_seed(0))
    x = torch.randn(2, 3, 64, 80)
    calls = _counting_batch_norms(monkeypatch)
    with torch.no_grad():
        ref = _unfolded(model, x, monkeypatch)
        unfolded_calls = calls[0]
        got = _outputs(model, x)
    assert unfolded_calls > 0 and calls[0] == unfolded_calls  # folded: no norm ran
    for a, b in zip(got, ref, strict=True):
        _close(a, b)


def test_fold_follows_a_statistic_changed_in_place(monkeypatch, randomise_bn):
    model = build_resnet(18, width=8).eval()
    randomise_bn(model, torch.Generator().manual_seed(0))
    x = torch.randn(1, 3, 32, 32)
    with torch.no_grad():
        before = _outputs(model, x)
        model.bn1.running_mean.add_(0.5)  # the stem's norm: every level changes
        after = _outputs(model, x)
        ref = _unfolded(model, x, monkeypatch)
    assert not torch.allclose(before[-1], after[-1])
    for a, b in zip(after, ref, strict=True):
        _close(a, b)


def test_frozen_model_folds_in_training_and_passes_input_gradients(monkeypatch, randomise_bn):
    """A frozen image model (eval, no parameter gradients) folds under autograd, and the
    gradient reaching its input is the unfolded one."""
    model = build_resnet_unet(18, width=8, out_channels=16).eval().requires_grad_(False)
    randomise_bn(model, torch.Generator().manual_seed(0))
    x = torch.randn(1, 3, 48, 64)
    grads = []
    for fold in (False, True):
        monkeypatch.setattr(layers, "FOLD_BATCH_NORMS", fold)
        calls = _counting_batch_norms(monkeypatch)
        xi = x.clone().requires_grad_(True)
        _outputs(model, xi)[0].square().sum().backward()
        grads.append(xi.grad)
        assert (calls[0] == 0) == fold
    _close(grads[1], grads[0])


def test_no_fold_where_the_pair_trains(monkeypatch, randomise_bn):
    """Train-mode norms update their statistics; eval-mode norms with trainable weights get
    their gradients: neither is folded."""
    model = build_resnet(18, width=8)
    randomise_bn(model, torch.Generator().manual_seed(0))
    x = torch.randn(2, 3, 32, 32)
    mean = model.bn1.running_mean.clone()
    model.train()
    _outputs(model, x)
    assert not torch.equal(mean, model.bn1.running_mean)
    model.eval()
    _outputs(model, x)[-1].sum().backward()
    assert model.bn1.weight.grad is not None and model.conv1.weight.grad is not None
    assert model.layer2[0].downsample[1].weight.grad is not None
