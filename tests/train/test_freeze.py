"""The shared freezing rules of both trainers, on a toy model with the real child names."""

from __future__ import annotations

import pytest
import torch

from online3d.config import TrainConfig
from online3d.train.freeze import freeze_for_training


class Toy(torch.nn.Module):
    def __init__(self, with_adapters: bool = True) -> None:
        super().__init__()
        self.image_net = torch.nn.Sequential(torch.nn.Linear(2, 2), torch.nn.BatchNorm1d(2))
        self.point_net = torch.nn.Sequential(torch.nn.Linear(2, 2), torch.nn.BatchNorm1d(2))
        self.adapters = torch.nn.Linear(2, 2) if with_adapters else None


def trainable(model: torch.nn.Module) -> set[str]:
    return {n.split(".")[0] for n, p in model.named_parameters() if p.requires_grad}


def test_image_frozen_only_when_asked():
    model = Toy()
    freeze_for_training(model, TrainConfig(stage=2), [model.image_net], freeze_image=False)
    assert trainable(model) == {"image_net", "point_net", "adapters"}
    model = Toy()
    freeze_for_training(model, TrainConfig(stage=2), [model.image_net, None], freeze_image=True)
    assert trainable(model) == {"point_net", "adapters"}


def test_adapters_only_leaves_only_adapters_and_survives_train_mode():
    model = Toy()
    keep = freeze_for_training(
        model, TrainConfig(stage=2, adapters_only=True), [model.image_net], freeze_image=True
    )
    assert trainable(model) == {"adapters"}
    model.train()  # what the training loop does before every step
    assert model.point_net[1].training
    keep()
    assert not model.image_net[1].training and not model.point_net[1].training
    assert model.adapters is not None and model.adapters.training
    before = model.point_net[1].running_mean.clone()
    model.point_net(torch.randn(8, 2) * 5 + 3)
    assert torch.equal(model.point_net[1].running_mean, before)


@pytest.mark.parametrize("stage, adapters", [(1, True), (2, False)])
def test_adapters_only_needs_stage_2_and_adapters(stage, adapters):
    model = Toy(with_adapters=adapters)
    with pytest.raises(ValueError, match="adapters_only"):
        freeze_for_training(
            model, TrainConfig(stage=stage, adapters_only=True), [model.image_net], True
        )


def test_frozen_bn_keeps_pretrained_statistics_while_weights_train():
    model = Toy()
    model.adapters = torch.nn.Sequential(torch.nn.Linear(2, 2), torch.nn.BatchNorm1d(2))
    keep = freeze_for_training(
        model, TrainConfig(stage=2, frozen_bn=True), [model.image_net], freeze_image=True
    )
    assert trainable(model) == {"point_net", "adapters"}  # weights still train
    model.train()
    keep()
    bn, adapter_bn = model.point_net[1], model.adapters[1]
    assert not bn.training and adapter_bn.training
    before, adapter_before = bn.running_mean.clone(), adapter_bn.running_mean.clone()
    model.adapters(model.point_net(torch.randn(8, 2) * 5 + 3))
    assert torch.equal(bn.running_mean, before)  # pre-trained statistics as loaded
    assert not torch.equal(adapter_bn.running_mean, adapter_before)  # the adapters' adapt
    # without the switch the same step moves the pre-trained statistics
    plain = Toy()
    freeze_for_training(plain, TrainConfig(stage=2), [plain.image_net], freeze_image=True)
    plain.train()
    ref = plain.point_net[1].running_mean.clone()
    plain.point_net(torch.randn(8, 2) * 5 + 3)
    assert not torch.equal(plain.point_net[1].running_mean, ref)
