"""Early image-to-point fusion (DESIGN.md section 1, step 3; TR3D-style).

Each point of the frame is projected into its image with ``K`` and ``T_wc``; the image
feature map is sampled there bilinearly; the samples are averaged per voxel and injected into
the point backbone's first features through a 1x1 sparse conv (a linear map) + BN + ReLU,
added residually.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from online3d.sparse import SparseConvTensor


def sample_image_features(
    feature_map: torch.Tensor, uv: torch.Tensor, batch: torch.Tensor, stride: int
) -> torch.Tensor:
    """Bilinear samples of a feature map at full-resolution pixel coordinates.

    Args:
        feature_map: (B, C, h, w) features at ``stride`` (h = ceil(H / stride)).
        uv: (P, 2) pixel coordinates (u column, v row) in the full-resolution image; pixel
            centres at integers.
        batch: (P,) image of each point.
        stride: the feature map's output stride.

    Returns:
        (P, C) features; points outside the image get zeros.
    """
    if not (torch.is_grad_enabled() and feature_map.requires_grad):
        return _bilinear_gather(feature_map, uv, batch, stride)
    B, C, h, w = feature_map.shape
    out = feature_map.new_zeros((len(uv), C))
    # align_corners=False: feature cell j covers pixels [j*s, (j+1)*s); centre (j+0.5)*s - 0.5
    gx = (uv[:, 0] + 0.5) / (stride * w) * 2 - 1
    gy = (uv[:, 1] + 0.5) / (stride * h) * 2 - 1
    for b in range(B):
        sel = torch.nonzero(batch == b).squeeze(1)
        if len(sel) == 0:
            continue
        grid = torch.stack([gx[sel], gy[sel]], dim=-1).view(1, 1, -1, 2).to(feature_map.dtype)
        s = F.grid_sample(
            feature_map[b : b + 1], grid, mode="bilinear", padding_mode="zeros",
            align_corners=False,
        )  # fmt: skip
        out = out.index_copy(0, sel, s.view(C, -1).t())
    return out


def _bilinear_gather(
    feature_map: torch.Tensor, uv: torch.Tensor, batch: torch.Tensor, stride: int
) -> torch.Tensor:
    """:func:`sample_image_features` without autograd (inference): the same bilinear weights
    and zero padding as ``grid_sample(align_corners=False)``, read as four row gathers from a
    channels-last copy of the map (grid_sample reads one channel plane at a time, and the
    per-image scatter of its transposed output was as slow again)."""
    B, C, h, w = feature_map.shape
    flat = feature_map.permute(0, 2, 3, 1).reshape(B * h * w, C)
    flat = torch.cat([flat, flat.new_zeros((1, C))])  # the row of absent corners
    # the pixel centre (u + 0.5) / stride - 0.5 in feature cells, as grid_sample unnormalises
    gx = (uv[:, 0] + 0.5) / (stride * w) * 2 - 1
    gy = (uv[:, 1] + 0.5) / (stride * h) * 2 - 1
    ix = (gx.to(feature_map.dtype) + 1) * (w / 2) - 0.5  # grid_sample's CPU kernel's order
    iy = (gy.to(feature_map.dtype) + 1) * (h / 2) - 0.5
    x0, y0 = torch.floor(ix), torch.floor(iy)
    fx, fy = ix - x0, iy - y0
    x0, y0 = x0.to(torch.int64), y0.to(torch.int64)
    base = batch.to(torch.int64) * (h * w)
    terms = []
    for dy, wy in ((0, 1 - fy), (1, fy)):
        for dx, wx in ((0, 1 - fx), (1, fx)):
            xx, yy = x0 + dx, y0 + dy
            ok = (xx >= 0) & (xx < w) & (yy >= 0) & (yy < h)
            row = torch.where(ok, base + yy * w + xx, B * h * w)
            terms.append(flat.index_select(0, row) * (wx * wy)[:, None])
    return sum(terms[1:], terms[0])  # corners summed in grid_sample's order


class ImageFusion(nn.Module):
    """Adds projected image features to the stem features: ``x + relu(bn(W f_img))``."""

    def __init__(self, image_channels: int, point_channels: int) -> None:
        super().__init__()
        self.proj = nn.Linear(image_channels, point_channels, bias=False)
        self.bn = nn.BatchNorm1d(point_channels)

    def forward(
        self,
        stem: SparseConvTensor,
        feature_map: torch.Tensor,
        stride: int,
        uv: torch.Tensor,
        batch: torch.Tensor,
        voxel_of_point: torch.Tensor,
    ) -> SparseConvTensor:
        """Fuse.

        Args:
            stem: stride-1 sparse features, one row per base voxel.
            feature_map: (B, C_img, h, w) image features at ``stride``.
            uv: (P, 2) pixel of every point in its image.
            batch: (P,) image of every point.
            voxel_of_point: (P,) row of ``stem`` holding each point.
        """
        per_point = sample_image_features(feature_map, uv, batch, stride)
        n = stem.features.shape[0]
        summed = per_point.new_zeros((n, per_point.shape[1])).index_add(
            0, voxel_of_point, per_point
        )
        counts = torch.bincount(voxel_of_point, minlength=n).clamp_(min=1).to(summed.dtype)
        pooled = summed / counts[:, None]
        return stem.replace_feature(stem.features + self.bn(self.proj(pooled)).relu())
