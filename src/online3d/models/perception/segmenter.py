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
from online3d.geometry.voxel import voxelize_points
from online3d.models.adapters.image_adapter import ImageMemoryAdapter, MemoryTo2DAdapter
from online3d.models.adapters.memory import PointMemory
from online3d.models.adapters.point_adapter import PointMemoryAdapter
from online3d.models.image.resnet import normalize_image
from online3d.models.image.unet import ResNetUNet
from online3d.models.point.fusion import ImageFusion, project_to_pixels
from online3d.models.point.minkunet import MinkUNet
from online3d.sparse import make_sparse


@dataclass
class StreamState:
    """Memory of B parallel streams: per adapted level a point memory, per adapted image
    level the shifted-channel cache, and the step counter ``t``."""

    point_memory: dict[int, PointMemory]
    image_cache: dict[int, torch.Tensor | None]
    t: int = 0

    def reset(self) -> None:
        for m in self.point_memory.values():
            m.reset()
        for k in self.image_cache:
            self.image_cache[k] = None
        self.t = 0

    def detach_(self) -> None:
        for m in self.point_memory.values():
            m.detach_()
        for k, v in self.image_cache.items():
            self.image_cache[k] = None if v is None else v.detach()

    def state_dict(self) -> dict:
        return {
            "t": self.t,
            "point_memory": {str(k): m.state_dict() for k, m in self.point_memory.items()},
            "image_cache": {
                str(k): None if v is None else v.detach().cpu().clone()
                for k, v in self.image_cache.items()
            },
        }

    def load_state_dict(self, state: dict) -> None:
        if set(state["point_memory"]) != {str(k) for k in self.point_memory}:
            raise ValueError(
                f"stream state has memory levels {sorted(state['point_memory'])}, the model "
                f"{sorted(self.point_memory)}"
            )
        for k, m in self.point_memory.items():
            m.load_state_dict(state["point_memory"][str(k)])
        for k in self.image_cache:
            v = state["image_cache"].get(str(k))
            self.image_cache[k] = None if v is None else v.clone()
        self.t = int(state["t"])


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


class OnlineAdapters(nn.Module):
    """The adapters of one model, keyed by the level they adapt."""

    def __init__(
        self,
        point: dict[int, PointMemoryAdapter],
        image: dict[int, ImageMemoryAdapter],
        to2d: dict[int, tuple[int, MemoryTo2DAdapter]],
    ) -> None:
        super().__init__()
        self.point = nn.ModuleDict({str(k): v for k, v in point.items()})
        self.image = nn.ModuleDict({str(k): v for k, v in image.items()})
        self.to2d = nn.ModuleDict({str(k): v for k, (_, v) in to2d.items()})
        self.to2d_source = {k: src for k, (src, _) in to2d.items()}

    def new_state(self) -> StreamState:
        return StreamState(
            point_memory={int(k): a.new_memory() for k, a in self.point.items()},
            image_cache={int(k): None for k in self.image},
        )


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
        ad = self.adapters
        if ad is not None and state is not None and len(ad.image):
            feats = list(feats)
            for key, adapter in ad.image.items():
                lvl = int(key)
                extra = None
                if key in ad.to2d:
                    src = ad.to2d_source[lvl]
                    stride = 2 ** (src + 1)
                    extra = ad.to2d[key](
                        state.point_memory[src],
                        self.voxel_size * stride,
                        batch.K,
                        batch.T_wc,
                        self.image_net.encoder_strides[lvl],
                        tuple(feats[lvl].shape[-2:]),
                        batch.size,
                    )
                feats[lvl], state.image_cache[lvl] = adapter(
                    feats[lvl], state.image_cache[lvl], extra
                )
        return self.image_net.decode(feats), feats

    def forward(self, batch: Batch, state: StreamState | None = None) -> SegmenterOutput:
        """One step for B frames (one per stream). ``state`` is updated in place."""
        centred = batch.colors - 0.5
        vox, pooled, inverse = voxelize_points(
            batch.points, self.voxel_size, features=centred, batch=batch.batch
        )
        x, origin = make_sparse(pooled, vox[:, 1:], batch=vox[:, 0].long(), batch_size=batch.size)
        stem = self.point_net.forward_stem(x)
        aux = None
        if self.image_net is not None:
            img, _ = self.image_features(batch, state)
            if self.aux_head is not None:
                aux = self.aux_head(img)
            uvz = project_to_pixels(batch.points, batch.K[batch.batch], batch.T_wc[batch.batch])
            assert self.fusion is not None
            stem = self.fusion(
                stem, img, self.image_net.out_stride, uvz[:, :2], batch.batch, inverse
            )
        levels = self.point_net.encode(stem)
        ad = self.adapters
        if ad is not None and state is not None:
            for key, adapter in ad.point.items():
                j = int(key)
                levels[j] = adapter(levels[j], origin, 2 ** (j + 1), state.point_memory[j], state.t)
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
