"""ResNet-18/34/50 image encoders in plain torch (torchvision is not available here).

The layout is the standard one (He et al. 2016; torchvision's "v1.5": the stride of a
Bottleneck sits in its 3x3 conv). ``width`` scales every channel count: ``width=64`` is the
standard network (its parameter count without the fc layer equals torchvision's), CPU
configurations use 16 or 32.

:meth:`ResNet.encode` returns the five encoder levels
``[stem (stride 2), c2 (4), c3 (8), c4 (16), c5 (32)]`` so that image memory adapters can
modify chosen levels between the encoder and a decoder (:mod:`.unet`, :mod:`.fpn`).

Sizes: every stride-2 op here (7x7/p3 conv, 3x3/p1 max pool, 3x3/p1 and 1x1 convs) maps a
side of length n to ceil(n / 2), so a level of stride s has spatial size
``(ceil(H / s), ceil(W / s))`` for any input size H x W.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from online3d.models.image.layers import conv1x1, conv3x3, conv_bn, init_weights
from online3d.models.norm import FoldedWeights

IMAGENET_MEAN: tuple[float, float, float] = (0.485, 0.456, 0.406)
"""Per-channel RGB mean of ImageNet, for images scaled to [0, 1]."""
IMAGENET_STD: tuple[float, float, float] = (0.229, 0.224, 0.225)
"""Per-channel RGB standard deviation of ImageNet, for images scaled to [0, 1]."""


def normalize_image(rgb: torch.Tensor | np.ndarray) -> torch.Tensor:
    """Turn uint8 RGB images into the normalised float input of the image models.

    Args:
        rgb: (H, W, 3) or (B, H, W, 3) uint8 RGB (a torch tensor on any device, or a numpy
            array), e.g. ``Frame.rgb``.

    Returns:
        (B, 3, H, W) float32 on ``rgb``'s device (B = 1 for a single image), contiguous,
        ``(rgb / 255 - IMAGENET_MEAN) / IMAGENET_STD`` per channel.
    """
    if isinstance(rgb, np.ndarray):
        rgb = torch.from_numpy(np.ascontiguousarray(rgb))
    if not isinstance(rgb, torch.Tensor):
        raise TypeError(f"normalize_image: expected a uint8 tensor or array, got {type(rgb)}")
    if rgb.dtype != torch.uint8:
        raise ValueError(
            f"normalize_image: expected uint8 RGB in 0..255, got dtype {rgb.dtype}; "
            "convert floats with (x * 255).round().to(torch.uint8) or normalise them yourself"
        )
    if rgb.dim() == 3:
        rgb = rgb.unsqueeze(0)
    if rgb.dim() != 4 or rgb.shape[-1] != 3:
        raise ValueError(
            f"normalize_image: expected shape (H, W, 3) or (B, H, W, 3), got {tuple(rgb.shape)}"
        )
    x = rgb.permute(0, 3, 1, 2).to(torch.float32)
    scale = torch.tensor(IMAGENET_STD, dtype=torch.float32, device=x.device) * 255.0
    mean = torch.tensor(IMAGENET_MEAN, dtype=torch.float32, device=x.device) * 255.0
    return ((x - mean.view(1, 3, 1, 1)) / scale.view(1, 3, 1, 1)).contiguous()


class BasicBlock(nn.Module):
    """Two 3x3 conv-BN (ReLU between) plus a shortcut; output ``planes`` channels.

    Input (B, in_channels, h, w) -> (B, planes, ceil(h / stride), ceil(w / stride)). The
    shortcut is a 1x1 conv + BN when the stride or channel count changes, else identity.
    """

    expansion = 1

    def __init__(self, in_channels: int, planes: int, stride: int = 1) -> None:
        super().__init__()
        out = planes * self.expansion
        self.conv1 = conv3x3(in_channels, planes, stride)
        self.bn1 = nn.BatchNorm2d(planes)
        self.conv2 = conv3x3(planes, out)
        self.bn2 = nn.BatchNorm2d(out)
        self.relu = nn.ReLU(inplace=True)
        self.downsample: nn.Module | None = None
        if stride != 1 or in_channels != out:
            self.downsample = nn.Sequential(conv1x1(in_channels, out, stride), nn.BatchNorm2d(out))
        self.out_channels = out
        self._folded = [FoldedWeights() for _ in range(3)]

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        f = self._folded
        identity = x if self.downsample is None else _shortcut(self.downsample, x, f[2])
        y = self.relu(conv_bn(self.conv1, self.bn1, x, f[0]))
        y = conv_bn(self.conv2, self.bn2, y, f[1])
        return self.relu(y + identity)


class Bottleneck(nn.Module):
    """1x1 reduce, 3x3 (carries the stride), 1x1 expand x4, plus a shortcut.

    Input (B, in_channels, h, w) -> (B, 4 * planes, ceil(h / stride), ceil(w / stride)).
    """

    expansion = 4

    def __init__(self, in_channels: int, planes: int, stride: int = 1) -> None:
        super().__init__()
        out = planes * self.expansion
        self.conv1 = conv1x1(in_channels, planes)
        self.bn1 = nn.BatchNorm2d(planes)
        self.conv2 = conv3x3(planes, planes, stride)
        self.bn2 = nn.BatchNorm2d(planes)
        self.conv3 = conv1x1(planes, out)
        self.bn3 = nn.BatchNorm2d(out)
        self.relu = nn.ReLU(inplace=True)
        self.downsample: nn.Module | None = None
        if stride != 1 or in_channels != out:
            self.downsample = nn.Sequential(conv1x1(in_channels, out, stride), nn.BatchNorm2d(out))
        self.out_channels = out
        self._folded = [FoldedWeights() for _ in range(4)]

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        f = self._folded
        identity = x if self.downsample is None else _shortcut(self.downsample, x, f[3])
        y = self.relu(conv_bn(self.conv1, self.bn1, x, f[0]))
        y = self.relu(conv_bn(self.conv2, self.bn2, y, f[1]))
        y = conv_bn(self.conv3, self.bn3, y, f[2])
        return self.relu(y + identity)


def _max_pool(pool: nn.Module, x: torch.Tensor) -> torch.Tensor:
    """``pool(x)`` in ``x``'s layout; an NCHW CPU input through a channels-last copy (the same
    maxima: on this project's 2-core CPU PyTorch's NCHW kernel took 1.3 ms for the
    16 x 120 x 160 stem of a 320 x 240 frame, its NHWC kernel with both copies 0.25 ms). The
    perceiver's image networks run channels-last already (``perceiver._for_inference``)."""
    if x.device.type != "cpu" or x.dim() != 4 or not x.is_contiguous():
        return pool(x)
    return pool(x.contiguous(memory_format=torch.channels_last)).contiguous()


def _shortcut(downsample: nn.Module, x: torch.Tensor, cache: FoldedWeights) -> torch.Tensor:
    """A block's projection shortcut (1x1 conv + BN) through :func:`conv_bn`; any other
    module as it is."""
    if (isinstance(downsample, nn.Sequential) and len(downsample) == 2
            and isinstance(downsample[0], nn.Conv2d)
            and isinstance(downsample[1], nn.modules.batchnorm._BatchNorm)):  # fmt: skip
        return conv_bn(downsample[0], downsample[1], x, cache)
    return downsample(x)


class ResNet(nn.Module):
    """ResNet encoder without the classification head.

    Args:
        block: :class:`BasicBlock` or :class:`Bottleneck`.
        layers: number of blocks in layer1..layer4, e.g. ``[2, 2, 2, 2]`` for ResNet-18.
        in_channels: input channels (3 for RGB).
        width: channels of the stem and of layer1's blocks (before expansion); layer k has
            ``width * 2**(k-1)`` planes. 64 is the standard network.

    Attributes:
        out_channels: channels of the five levels returned by :meth:`encode`.
        strides: their strides ``[2, 4, 8, 16, 32]``.
    """

    def __init__(
        self,
        block: type[BasicBlock] | type[Bottleneck],
        layers: list[int],
        in_channels: int = 3,
        width: int = 64,
    ) -> None:
        super().__init__()
        if len(layers) != 4 or any(n < 1 for n in layers):
            raise ValueError(f"ResNet: layers must be 4 positive block counts, got {layers}")
        if width < 1 or in_channels < 1:
            raise ValueError(
                f"ResNet: width and in_channels must be >= 1, got {width}, {in_channels}"
            )
        self.in_channels = in_channels
        self.conv1 = nn.Conv2d(in_channels, width, 7, stride=2, padding=3, bias=False)
        self.bn1 = nn.BatchNorm2d(width)
        self._folded = FoldedWeights()
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(3, stride=2, padding=1)
        channels = width
        stages = []
        for k, n in enumerate(layers):
            planes = width * 2**k
            blocks = []
            for j in range(n):
                stride = 2 if (k > 0 and j == 0) else 1
                blk = block(channels, planes, stride)
                channels = blk.out_channels
                blocks.append(blk)
            stages.append(nn.Sequential(*blocks))
        self.layer1, self.layer2, self.layer3, self.layer4 = stages
        self.out_channels: list[int] = [width] + [width * 2**k * block.expansion for k in range(4)]
        self.strides: list[int] = [2, 4, 8, 16, 32]
        init_weights(self)

    def encode(self, x: torch.Tensor) -> list[torch.Tensor]:
        """Encoder levels of a normalised image batch.

        Args:
            x: (B, in_channels, H, W) float, normalised (see :func:`normalize_image`).

        Returns:
            ``[stem, c2, c3, c4, c5]``; level i is (B, out_channels[i], ceil(H / s),
            ceil(W / s)) with s = strides[i]. ``stem`` is taken after conv-BN-ReLU, before
            the max pool.
        """
        if x.dim() != 4 or x.shape[1] != self.in_channels:
            raise ValueError(
                f"ResNet.encode: expected input (B, {self.in_channels}, H, W), got "
                f"{tuple(x.shape)}; images (H, W, 3) uint8 go through normalize_image first"
            )
        stem = self.relu(conv_bn(self.conv1, self.bn1, x, self._folded))
        c2 = self.layer1(_max_pool(self.maxpool, stem))
        c3 = self.layer2(c2)
        c4 = self.layer3(c3)
        c5 = self.layer4(c4)
        return [stem, c2, c3, c4, c5]

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        """Same as :meth:`encode`."""
        return self.encode(x)


def resnet18(in_channels: int = 3, width: int = 64) -> ResNet:
    """ResNet-18: BasicBlock, [2, 2, 2, 2]; level channels [w, w, 2w, 4w, 8w]."""
    return ResNet(BasicBlock, [2, 2, 2, 2], in_channels, width)


def resnet34(in_channels: int = 3, width: int = 64) -> ResNet:
    """ResNet-34: BasicBlock, [3, 4, 6, 3]; level channels [w, w, 2w, 4w, 8w]."""
    return ResNet(BasicBlock, [3, 4, 6, 3], in_channels, width)


def resnet50(in_channels: int = 3, width: int = 64) -> ResNet:
    """ResNet-50: Bottleneck, [3, 4, 6, 3]; level channels [w, 4w, 8w, 16w, 32w]."""
    return ResNet(Bottleneck, [3, 4, 6, 3], in_channels, width)


def build_resnet(depth: int, width: int = 64, in_channels: int = 3) -> ResNet:
    """ResNet encoder of the given depth (18, 34 or 50)."""
    if depth == 18:
        return resnet18(in_channels, width)
    if depth == 34:
        return resnet34(in_channels, width)
    if depth == 50:
        return resnet50(in_channels, width)
    raise ValueError(f"build_resnet: depth must be 18, 34 or 50, got {depth}")
