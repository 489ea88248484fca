"""Builder of the detector (explicit construction from :class:`DetectorConfig`)."""

from __future__ import annotations

from online3d.config import DetectorConfig
from online3d.models.heads.fcaf3d import FCAF3DHead
from online3d.models.image.fpn import build_resnet_fpn
from online3d.models.perception.build import build_adapters
from online3d.models.perception.detector import Detector
from online3d.models.point.fusion import ImageFusion
from online3d.models.point.sparse_resnet import SparseResNet


def build_detector(cfg: DetectorConfig) -> Detector:
    """FCAF3D-SV, or FCAF3D-SV + adapters when ``cfg.adapters`` is set."""
    if cfg.backbone.in_channels != 3:
        raise ValueError(
            f"DetectorConfig.backbone.in_channels must be 3 (voxel colours), got "
            f"{cfg.backbone.in_channels}"
        )
    backbone = SparseResNet(cfg.backbone)
    image_net = fusion = None
    if cfg.image is not None:
        image_net = build_resnet_fpn(cfg.image.depth, cfg.image.width, cfg.image.out_channels)
        fusion = ImageFusion(image_net.out_channels, backbone.stem_channels)
    head = FCAF3DHead(backbone.out_channels, cfg.num_classes, cfg.head, backbone.strides)
    adapters = None
    if cfg.adapters is not None:
        img_ch = None if image_net is None else list(image_net.encoder_channels)
        adapters = build_adapters(cfg.adapters, backbone.out_channels, img_ch)
    return Detector(image_net, backbone, fusion, head, cfg.voxel_size, adapters)
