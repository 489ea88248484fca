"""RGB-D 3D object detector: FCAF3D-SV, and its online version with memory-based adapters.

Per frame (DESIGN.md section 1): ResNet-FPN encoder -> (image adapters on res3..res5, reading
the point memory of t-1 through the 3D-to-2D adapters) -> FPN decoder -> early fusion of P2
(stride 4) into the sparse ResNet stem -> 4 backbone levels (strides 2..16) -> (point memory
adapters on the 4 levels) -> FCAF3D head -> per-level boxes.

Without adapters (``adapters is None``) this is FCAF3D-SV; with them an SV checkpoint loads
with ``strict=False`` (only ``adapters.*`` keys missing) and, untrained, gives the SV outputs.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
from torch import nn

from online3d.data.preprocess import Batch
from online3d.models.adapters.online import OnlineAdapters, StreamState
from online3d.models.heads.fcaf3d import (
    FCAF3DHead,
    LevelPredictions,
    predict_boxes,
)
from online3d.models.heads.fcaf3d_targets import fcaf3d_loss
from online3d.models.image.fpn import FPN
from online3d.models.image.resnet import normalize_image
from online3d.models.point.fusion import ImageFusion
from online3d.models.point.sparse_resnet import (
    SparseResNet,
)
from online3d.sparse import SparseConvTensor, make_sparse


@dataclass
class DetectorOutput:
    """Outputs of one step.

    Attributes:
        levels: per-voxel predictions of the 4 levels, finest first (anchors = voxel
            centres, ``levels[i].centres``, world metres).
        batch_size: number of frames B.
        origin: (3,) int64 world base-voxel coordinate of grid index 0.
    """

    levels: list[LevelPredictions]
    batch_size: int
    origin: torch.Tensor
    extras: dict = field(default_factory=dict)


class Detector(nn.Module):
    """FCAF3D-SV (``adapters=None``) or FCAF3D-SV + memory-based adapters.

    Args:
        image_net: ResNet-FPN or None for a point-only model.
        backbone: the sparse ResNet.
        fusion: early fusion of the FPN's P2 into the stem (None without image).
        head: the FCAF3D head.
        voxel_size: base voxel edge, metres.
        adapters: optional :class:`OnlineAdapters`.
    """

    def __init__(
        self,
        image_net: FPN | None,
        backbone: SparseResNet,
        fusion: ImageFusion | None,
        head: FCAF3DHead,
        voxel_size: float,
        adapters: OnlineAdapters | None = None,
    ) -> None:
        super().__init__()
        if (image_net is None) != (fusion is None):
            raise ValueError("Detector: image_net and fusion go together (both or neither)")
        self.image_net = image_net
        self.backbone = backbone
        self.fusion = fusion
        self.head = head
        self.voxel_size = voxel_size
        self.adapters = adapters
        self.point_strides = list(backbone.strides)

    @property
    def online(self) -> bool:
        return self.adapters is not None

    @property
    def num_classes(self) -> int:
        return self.head.num_classes

    def new_state(self) -> StreamState | None:
        """Fresh memory for a batch of streams (None for an SV model)."""
        return None if self.adapters is None else self.adapters.new_state()

    def image_features(self, batch: Batch, state: StreamState | None) -> torch.Tensor:
        """The FPN's finest map (B, C, ceil(H/4), ceil(W/4)) after the (optional) adapters."""
        assert self.image_net is not None
        feats = self.image_net.encode(normalize_image(batch.images))
        if self.adapters is not None and state is not None:
            feats = self.adapters.adapt_image(
                feats, state, batch.K, batch.T_wc, self.image_net.encoder_strides,
                self.voxel_size, self.point_strides,
            )  # fmt: skip
        return self.image_net.decode(feats)[0]

    def forward(self, batch: Batch, state: StreamState | None = None) -> DetectorOutput:
        """One step for B frames (one per stream). ``state`` is updated in place."""
        _, levels, origin, _ = self.encode(batch, state)
        preds = self.head(levels, origin, self.voxel_size)
        if state is not None:
            state.t += 1
        return DetectorOutput(preds, batch.size, origin)

    def encode(
        self, batch: Batch, state: StreamState | None = None
    ) -> tuple[SparseConvTensor, list[SparseConvTensor], torch.Tensor, torch.Tensor]:
        """Everything before the head: the (image-fused) stride-1 stem, the 4 backbone levels
        after the (optional) point memory adapters, the origin (3,) int64 and the (P,) int64 stem
        row of every input point. Updates the
        memories in ``state`` but not its step counter (the caller's step does)."""
        if len(batch.points) == 0:
            raise ValueError("Detector.forward: the batch has no points")
        vox, pooled, inverse = batch.voxels(self.voxel_size)
        x, origin = make_sparse(pooled, vox[:, 1:], batch=vox[:, 0].long(), batch_size=batch.size)
        stem = self.backbone.forward_stem(x)
        if self.image_net is not None:
            assert self.fusion is not None
            img = self.image_features(batch, state)
            uvz = batch.pixels()
            stem = self.fusion(
                stem, img, self.image_net.out_strides[0], uvz[:, :2], batch.batch, inverse
            )
        levels = self.backbone.encode(stem)
        if self.adapters is not None and state is not None:
            levels = self.adapters.adapt_points(levels, origin, self.point_strides, state)
        return stem, levels, origin, inverse

    def forward_clip(
        self, batches: list[Batch], state: StreamState | None = None
    ) -> list[DetectorOutput]:
        """A clip (list of steps of B streams) from a fresh memory, step by step."""
        state = self.new_state() if state is None else state
        return [self(b, state) for b in batches]

    def loss(
        self,
        output: DetectorOutput,
        gt_boxes: list[torch.Tensor],
        gt_classes: list[torch.Tensor],
    ) -> dict[str, torch.Tensor]:
        """FCAF3D losses ``{"cls", "box", "centerness", "total"}``.

        Args:
            output: this step's output.
            gt_boxes: per batch item, (M_b, 6) float world metres.
            gt_classes: per batch item, (M_b,) int64 SCANNET18 indices.
        """
        if len(gt_boxes) != output.batch_size:
            raise ValueError(
                f"Detector.loss: {len(gt_boxes)} GT box sets for {output.batch_size} frames"
            )
        return fcaf3d_loss(output.levels, gt_boxes, gt_classes, self.head.config)

    def predict(
        self,
        output: DetectorOutput,
        score_threshold: float = 0.01,
        nms_iou: float = 0.5,
        top_k: int = 1000,
    ) -> list[tuple[torch.Tensor, torch.Tensor, torch.Tensor]]:
        """Per frame ``(boxes (K, 6), scores (K,), classes (K,))``; see
        :func:`online3d.models.heads.fcaf3d.predict_boxes`."""
        return predict_boxes(output.levels, output.batch_size, score_threshold, nms_iou, top_k)
