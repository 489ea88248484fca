"""Small building blocks shared by the image models (ResNet, ResNet-UNet, FPN, heads).

Everything here is plain ``torch.nn`` / ``torch.nn.functional``; no torchvision. Every
convolution followed by a batch norm runs through :func:`conv_bn`, which folds the norm into
the convolution wherever nothing about the pair trains (inference, or a frozen image model in
training): one pass over the feature map instead of two, the same outputs within float
rounding. ``FOLD_BATCH_NORMS = False`` turns it off.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from online3d.models.norm import FoldedWeights, bn_tensors, fold_conv2d

FOLD_BATCH_NORMS = True
"""True (default): :func:`conv_bn` folds an eval-mode batch norm whose pair does not train
into its convolution (on this project's 2-core CPU, with the perceiver's channels-last weights,
its two image networks ran 10.4-11.7 -> 10.1 ms and 6.6-7.5 -> 6.3 ms a frame, the
single-view step 1.02x faster in an interleaved A/B). False: always the two layers."""


def conv3x3(in_channels: int, out_channels: int, stride: int = 1) -> nn.Conv2d:
    """3x3 convolution, padding 1, no bias (it is always followed by a BatchNorm)."""
    return nn.Conv2d(in_channels, out_channels, 3, stride=stride, padding=1, bias=False)


def conv1x1(in_channels: int, out_channels: int, stride: int = 1) -> nn.Conv2d:
    """1x1 convolution, no bias (it is always followed by a BatchNorm)."""
    return nn.Conv2d(in_channels, out_channels, 1, stride=stride, bias=False)


def conv_bn(conv: nn.Conv2d, bn: nn.BatchNorm2d, x: torch.Tensor,
            cache: FoldedWeights) -> torch.Tensor:  # fmt: skip
    """``bn(conv(x))``. Where the norm runs on its running statistics and neither layer's
    weights need gradients (inference, a frozen image model), one convolution with the norm
    folded in; its weights are kept in ``cache`` until a weight or statistic changes.

    Args:
        x: (B, C_in, H, W) float.

    Returns:
        (B, C_out, H', W'), as ``conv`` and ``bn`` give.
    """
    trains = torch.is_grad_enabled() and any(
        t is not None and t.requires_grad for t in (conv.weight, conv.bias, bn.weight, bn.bias)
    )
    if (not FOLD_BATCH_NORMS or bn.training or trains or not bn.affine
            or bn.running_var is None or conv.padding_mode != "zeros"):  # fmt: skip
        return bn(conv(x))
    sources = [conv.weight, *bn_tensors(bn)] + ([] if conv.bias is None else [conv.bias])

    def build() -> tuple[torch.Tensor, torch.Tensor]:
        return fold_conv2d(conv.weight, bn, conv.bias, x.dtype, x.device)

    w, b = cache.get(sources, x.dtype, x.device, build)
    return F.conv2d(x, w, b, conv.stride, conv.padding, conv.dilation, conv.groups)


class ConvBNReLU(nn.Sequential):
    """3x3 conv (no bias) + BatchNorm2d + ReLU; keeps the spatial size at stride 1."""

    def __init__(self, in_channels: int, out_channels: int, stride: int = 1) -> None:
        super().__init__(
            conv3x3(in_channels, out_channels, stride),
            nn.BatchNorm2d(out_channels),
            nn.ReLU(inplace=True),
        )
        self._folded = FoldedWeights()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self[2](conv_bn(self[0], self[1], x, self._folded))


def init_weights(module: nn.Module) -> None:
    """Kaiming-normal (fan_out, ReLU) for every conv, BN weight 1 / bias 0, zero conv biases.

    Applied recursively to ``module`` and all its children (``module.apply`` style).
    """
    for m in module.modules():
        if isinstance(m, nn.Conv2d | nn.ConvTranspose2d):
            nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
            if m.bias is not None:
                nn.init.zeros_(m.bias)
        elif isinstance(m, nn.BatchNorm2d | nn.GroupNorm):
            nn.init.ones_(m.weight)
            nn.init.zeros_(m.bias)


def resize_to(x: torch.Tensor, size: tuple[int, int] | torch.Size, mode: str) -> torch.Tensor:
    """Resample ``x`` (B, C, h, w) to exactly ``size`` = (H, W) (no-op when it already matches).

    ``mode`` is ``"bilinear"`` (align_corners=False) or ``"nearest"``. Interpolating to the
    skip connection's own size (rather than a fixed factor 2) is what makes the decoders work
    on image sizes that are not multiples of 32.
    """
    if tuple(x.shape[-2:]) == tuple(size):
        return x
    if mode == "bilinear":
        return F.interpolate(x, size=tuple(size), mode="bilinear", align_corners=False)
    return F.interpolate(x, size=tuple(size), mode=mode)


def check_levels(
    feats: list[torch.Tensor] | tuple[torch.Tensor, ...],
    channels: list[int],
    where: str,
) -> None:
    """Raise ``ValueError`` unless ``feats`` are 4-D maps with the expected channel counts.

    Used by the decoders so that an image adapter that changes a level's shape is reported
    at the decoder input (naming the level) instead of as a cryptic conv error.
    """
    if not isinstance(feats, list | tuple) or len(feats) != len(channels):
        n = len(feats) if isinstance(feats, list | tuple) else type(feats).__name__
        raise ValueError(
            f"{where}: expected a list of {len(channels)} encoder levels "
            f"(the output of encode()), got {n}"
        )
    batch = feats[0].shape[0] if feats[0].dim() == 4 else None
    for i, (f, c) in enumerate(zip(feats, channels, strict=True)):
        if f.dim() != 4 or f.shape[1] != c or f.shape[0] != batch:
            raise ValueError(
                f"{where}: encoder level {i} has shape {tuple(f.shape)}, expected "
                f"(B={batch}, {c}, h, w); an adapter must keep each level's shape"
            )
