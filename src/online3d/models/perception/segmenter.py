"""RGB-D semantic segmenter: MkNet-SV, and its online version with memory-based adapters.

Per frame (DESIGN.md section 1): image model -> (image adapters, reading the point memory of
t-1 through the 3D-to-2D adapters) -> early fusion into the MinkUNet stem -> encoder ->
(point adapters, updating the point memory) -> decoder -> per-voxel classifier -> per point.

Without adapters (``adapters is None``) this is MkNet-SV; with them, an SV checkpoint loads
unchanged (the adapters' parameters are extra keys) and, untrained, gives the SV outputs.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
from torch import nn

from online3d.data.preprocess import Batch
from online3d.models.adapters.online import OnlineAdapters, StreamState
from online3d.models.image.resnet import normalize_image
from online3d.models.image.unet import ResNetUNet
from online3d.models.point.fusion import ImageFusion
from online3d.models.point.minkunet import MinkUNet
from online3d.sparse import make_sparse


@dataclass
class SegmenterOutput:
    """Per-point and per-voxel outputs of one step.

    Attributes:
        logits: (P, num_classes) per input point.
        voxel_logits: (M, num_classes) per base voxel; voxel_of_point: (P,) row of each point.
        aux_logits: optional (B, num_classes, h, w) 2D auxiliary logits.
    """

    logits: torch.Tensor
    voxel_logits: torch.Tensor
    voxel_of_point: torch.Tensor
    aux_logits: torch.Tensor | None = None
    extras: dict = field(default_factory=dict)


class SemanticSegmenter(nn.Module):
    """MkNet-SV (``adapters=None``) or MkNet-SV + memory-based adapters.

    Args:
        image_net: ResNet-UNet (output stride 2) or None for a point-only model.
        point_net: MinkUNet.
        fusion: early fusion of ``image_net``'s output into the stem (None without image).
        num_classes: classes of the per-voxel classifier.
        voxel_size: base voxel edge, metres.
        adapters: optional :class:`OnlineAdapters`.
        aux_head: optional 2D head on the image features (image pre-training).
    """

    def __init__(
        self,
        image_net: ResNetUNet | None,
        point_net: MinkUNet,
        fusion: ImageFusion | None,
        num_classes: int,
        voxel_size: float,
        adapters: OnlineAdapters | None = None,
        aux_head: nn.Module | None = None,
    ) -> None:
        super().__init__()
        if (image_net is None) != (fusion is None):
            raise ValueError("image_net and fusion go together")
        self.image_net = image_net
        self.point_net = point_net
        self.fusion = fusion
        self.head = nn.Linear(point_net.out_channels, num_classes)
        self.num_classes = num_classes
        self.voxel_size = voxel_size
        self.adapters = adapters
        self.aux_head = aux_head
        self.point_strides = list(point_net.strides[1:])

    @property
    def online(self) -> bool:
        return self.adapters is not None

    def new_state(self) -> StreamState | None:
        """Fresh memory for a batch of streams (None for an SV model)."""
        return None if self.adapters is None else self.adapters.new_state()

    def image_features(
        self, batch: Batch, state: StreamState | None
    ) -> tuple[torch.Tensor, list[torch.Tensor]]:
        """Decoded image features (B, C, h, w) at stride 2 and the (adapted) encoder levels."""
        assert self.image_net is not None
        x = normalize_image(batch.images)
        feats = self.image_net.encode(x)
        if self.adapters is not None and state is not None:
            feats = self.adapters.adapt_image(
                feats, state, batch.K, batch.T_wc, self.image_net.encoder_strides,
                self.voxel_size, self.point_strides,
            )  # fmt: skip
        return self.image_net.decode(feats), feats

    def forward(self, batch: Batch, state: StreamState | None = None) -> SegmenterOutput:
        """One step for B frames (one per stream). ``state`` is updated in place."""
        vox, pooled, inverse = batch.voxels(self.voxel_size)
        x, origin = make_sparse(pooled, vox[:, 1:], batch=vox[:, 0].long(), batch_size=batch.size)
        stem = self.point_net.forward_stem(x)
        aux = None
        if self.image_net is not None:
            img, _ = self.image_features(batch, state)
            if self.aux_head is not None:
                aux = self.aux_head(img)
            uvz = batch.pixels()
            assert self.fusion is not None
            stem = self.fusion(
                stem, img, self.image_net.out_stride, uvz[:, :2], batch.batch, inverse
            )
        levels = self.point_net.encode(stem)
        if self.adapters is not None and state is not None:
            levels = self.adapters.adapt_points(levels, origin, self.point_strides, state)
        out = self.point_net.decode(stem, levels)
        voxel_logits = self.head(out.features)
        if state is not None:
            state.t += 1
        return SegmenterOutput(
            logits=voxel_logits.index_select(0, inverse),
            voxel_logits=voxel_logits,
            voxel_of_point=inverse,
            aux_logits=aux,
        )

    def forward_clip(
        self, batches: list[Batch], state: StreamState | None = None
    ) -> list[SegmenterOutput]:
        """A clip (list of steps of B streams) from a fresh memory, step by step."""
        state = self.new_state() if state is None else state
        return [self(b, state) for b in batches]
