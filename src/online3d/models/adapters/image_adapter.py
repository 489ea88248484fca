"""Image memory-based adapter (channel shift) and the 3D-to-2D adapter (paper 3.3, 3.4).

Image adapter, per adapted image level with C channels (C' = C / 2):
    y = R1(f) (+ 3D-to-2D features);  cache_t = y[:, :C'/tau];  y[:, :C'/tau] = cache_{t-1}
    f' = f + R2(BN(conv3x3(ReLU(BN(conv3x3(y))))))
with R2 zero-initialised (only R2: zeroing every layer would leave them all without gradient).
With ``temporal_shift=False`` (config ``image_shift``; the ablation without the shift) the
first C'/tau channels keep the current frame's values: the output of frame t ignores t-1.

3D-to-2D adapter: the point memory of a level (state after t-1) is projected into the
current camera, quantised to the image level's stride, max-pooled per pixel, aggregated by two
2D submanifold convs and densified (zeros elsewhere); its last layer is zero-initialised.
"""

from __future__ import annotations

from functools import partial

import torch
import torch.nn.functional as F
from torch import nn

from online3d.geometry.camera import project_to_pixels
from online3d.models.adapters.memory import PointMemory
from online3d.models.image.layers import conv_bn
from online3d.models.norm import FoldedWeights, RowBatchNorm1d, bn_tensors, fold_conv2d
from online3d.sparse import SparseConvTensor, SubMConv2d


class ImageMemoryAdapter(nn.Module):
    """Channel-shift adapter for one image level.

    Args:
        channels: C of the level.
        tau: shift ratio (paper 8): C' / tau channels are cached and shifted in.
        temporal_shift: replace those channels by the previous frame's cache (paper: yes).
            False: they keep the current frame's values (the rest of the block is unchanged;
            the cache is still returned, so the stream state keeps its layout).
    """

    def __init__(self, channels: int, tau: int = 8, temporal_shift: bool = True) -> None:
        super().__init__()
        inner = max(channels // 2, 1)
        self.inner = inner
        self.shift = max(inner // tau, 1)
        self.temporal_shift = temporal_shift
        self.r1 = nn.Conv2d(channels, inner, 1, bias=False)
        self.body = nn.Sequential(
            nn.Conv2d(inner, inner, 3, padding=1, bias=False),
            nn.BatchNorm2d(inner),
            nn.ReLU(inplace=True),
            nn.Conv2d(inner, inner, 3, padding=1, bias=False),
            nn.BatchNorm2d(inner),
        )
        self.r2 = nn.Conv2d(inner, channels, 1, bias=True)
        self.fold_eval = True
        """True (default): inference (eval mode, no autograd) runs the body's two 3x3
        convolutions with their batch norms folded in (cached until a weight or statistic
        changes): the same outputs within 1e-5, two fewer passes over the maps. False: the
        layers as in training."""
        self._folded = (FoldedWeights(), FoldedWeights())
        self.zero_init()

    def zero_init(self) -> None:
        nn.init.zeros_(self.r2.weight)
        nn.init.zeros_(self.r2.bias)

    def forward(
        self, x: torch.Tensor, cache: torch.Tensor | None, extra: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Refine one frame's level.

        Args:
            x: (B, C, h, w) features of frame t.
            cache: (B, C'/tau, h, w) cached channels of frame t-1, or None (zeros); unused
                when ``temporal_shift`` is False.
            extra: optional (B, C', h, w) 3D-to-2D features added to R1's output.

        Returns:
            refined (B, C, h, w) and the new cache (B, C'/tau, h, w).
        """
        y = self.r1(x)
        if extra is not None:
            y = y + extra
        new_cache = y[:, : self.shift]
        if self.temporal_shift:
            if cache is None or cache.shape != new_cache.shape:
                cache = torch.zeros_like(new_cache)
            y = torch.cat([cache, y[:, self.shift :]], dim=1)
        return x + self.r2(self._body(y)), new_cache

    def _body(self, y: torch.Tensor) -> torch.Tensor:
        """The body as its layers in training (or with ``fold_eval`` False); in inference its
        two conv-BN pairs folded by :func:`~online3d.models.image.layers.conv_bn`."""
        if not self.fold_eval or self.training or torch.is_grad_enabled():
            return self.body(y)
        conv1, bn1, relu, conv2, bn2 = self.body
        y = relu(conv_bn(conv1, bn1, y, self._folded[0]))
        return conv_bn(conv2, bn2, y, self._folded[1])


def project_memory(
    memory: PointMemory,
    voxel_size: float,
    K: torch.Tensor,
    T_wc: torch.Tensor,
    image_stride: int,
    size: tuple[int, int],
) -> tuple[torch.Tensor, torch.Tensor] | None:
    """Memory voxel centres projected into the current views, max-pooled per feature pixel,
    as a dense grid over the (small) feature maps.

    Args:
        memory: point memory (coords (M, 4) = batch + world voxel at edge ``voxel_size``).
        voxel_size: memory voxel edge, metres.
        K: (B, 3, 3); T_wc: (B, 4, 4) of the current frames.
        image_stride: stride of the image level; size: its (h, w).

    Returns:
        None if nothing projects inside, else ``(pooled (B * h * w, C), touched (B * h * w,)
        bool)`` in (b, row, col) order: the channel-wise max over the voxels landing on each
        pixel, -inf where none does (:func:`grid_sites` lists the touched ones).

    In inference the projection (which voxels land on which pixel) is computed once per
    memory state and view (:meth:`PointMemory.derived`): the segmenter's and the detector's
    levels on one stream share it.
    """
    if len(memory) == 0:
        return None
    batch_size = int(K.shape[0])
    if torch.is_grad_enabled():
        where = _projection(memory.coords, voxel_size, K, T_wc, image_stride, size)
    else:  # the other model's level on the same stream holds the same voxels: project once
        camera = (tuple(K.detach().flatten().tolist()), tuple(T_wc.detach().flatten().tolist()))
        key = ("projection", voxel_size, image_stride, tuple(size), camera)
        project = partial(_projection, memory.coords, voxel_size, K, T_wc, image_stride, size)
        where = memory.derived(key, None, project)
    if where is None:
        return None
    rows, cell, touched = where
    feats = memory.features.index_select(0, rows)
    c = feats.shape[1]
    h, w = size
    grid = feats.new_full((batch_size * h * w, c), float("-inf")).scatter_reduce(
        0, cell.view(-1, 1).expand(-1, c), feats, reduce="amax", include_self=False
    )
    return grid, touched


def _projection(
    coords: torch.Tensor,
    voxel_size: float,
    K: torch.Tensor,
    T_wc: torch.Tensor,
    image_stride: int,
    size: tuple[int, int],
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None:
    """Where memory voxels ``coords`` (M, 4) land in the current views: ``(rows (P,) of
    those inside a view, their cells (P,) in (b, row, col) order, touched (B * h * w,)
    bool)``, or None if none does. A single view (B = 1) is projected with one matrix."""
    h, w = size
    b = coords[:, 0]
    centres = (coords[:, 1:].to(K.dtype) + 0.5) * voxel_size
    if K.shape[0] == 1:
        uvz = project_to_pixels(centres, K[0], T_wc[0])
    else:
        uvz = project_to_pixels(centres, K[b], T_wc[b])
    px = torch.floor((uvz[:, 0] + 0.5) / image_stride).to(torch.int64)
    py = torch.floor((uvz[:, 1] + 0.5) / image_stride).to(torch.int64)
    ok = (uvz[:, 2] > 0.05) & (px >= 0) & (px < w) & (py >= 0) & (py < h)
    rows = torch.nonzero(ok).squeeze(1)
    if len(rows) == 0:
        return None
    # one cell per (image, row, col): a dense max-pool over the (small) feature grid; no sort
    # of the projected voxels
    cell = (b[rows] * h + py[rows]) * w + px[rows]
    touched = torch.zeros(int(K.shape[0]) * h * w, dtype=torch.bool, device=cell.device)
    touched[cell] = True
    return rows, cell, touched


def grid_sites(
    grid: tuple[torch.Tensor, torch.Tensor], size: tuple[int, int]
) -> tuple[torch.Tensor, torch.Tensor]:
    """The touched pixels of :func:`project_memory`'s grid: ``(sites (S, 3) int64 (b, row,
    col)`` in that order, each once, ``features (S, C))``."""
    pooled, touched = grid
    h, w = size
    sites = torch.nonzero(touched).squeeze(1)
    uniq = torch.stack([sites // (h * w), (sites // w) % h, sites % w], dim=1)
    return uniq, pooled.index_select(0, sites)


class MemoryTo2DAdapter(nn.Module):
    """Projects a point memory level into the current view as dense 2D features.

    Args:
        point_channels: C_3D of the memory level.
        out_channels: C' of the image adapter it feeds.
    """

    def __init__(self, point_channels: int, out_channels: int) -> None:
        super().__init__()
        self.conv1 = SubMConv2d(point_channels, out_channels, 3, indice_key="p2d")
        self.bn1 = RowBatchNorm1d(out_channels)
        self.conv2 = SubMConv2d(out_channels, out_channels, 3, indice_key="p2d")
        self.bn2 = RowBatchNorm1d(out_channels)
        self.out_channels = out_channels
        self.dense_eval = True
        """True (default): inference runs the two submanifold convolutions as dense 3x3
        convolutions over the (small) feature grid, batch norms folded in, masked to the
        projected pixels: the same outputs (within 1e-5) without sparse kernel maps. False:
        the sparse layers, as in training."""
        self._folded = FoldedWeights()
        self.zero_init()

    def zero_init(self) -> None:
        nn.init.zeros_(self.bn2.weight)
        nn.init.zeros_(self.bn2.bias)

    def folded(self, dtype: torch.dtype, device: torch.device) -> tuple[torch.Tensor, ...]:
        """``(w1, b1, w2, b2)``: the two layers as dense conv2d weights (C_out, C_in, 3, 3)
        with their batch norms folded in; cached until one of their tensors changes."""
        sources = [self.conv1.weight, self.conv2.weight, *bn_tensors(self.bn1, self.bn2)]

        def build() -> tuple[torch.Tensor, ...]:
            # spconv's (C_out, kh, kw, C_in) -> torch's (C_out, C_in, kh, kw)
            return tuple(t for conv, bn in ((self.conv1, self.bn1), (self.conv2, self.bn2))
                         for t in fold_conv2d(conv.weight.permute(0, 3, 1, 2), bn, conv.bias,
                                               dtype, device))  # fmt: skip

        return self._folded.get(sources, dtype, device, build)

    def _dense_forward(
        self, grid: tuple[torch.Tensor, torch.Tensor], batch_size: int, size: tuple[int, int]
    ) -> torch.Tensor:
        """The inference path of :meth:`forward` over :func:`project_memory`'s grid."""
        pooled, touched = grid
        h, w = size
        x = torch.where(touched[:, None], pooled, 0.0).view(batch_size, h, w, -1)
        x = x.permute(0, 3, 1, 2)
        mask = touched.view(batch_size, 1, h, w).to(x.dtype)
        w1, b1, w2, b2 = self.folded(x.dtype, x.device)
        y = F.conv2d(x, w1, b1, padding=1).relu_().mul_(mask)
        return F.conv2d(y, w2, b2, padding=1).mul_(mask)

    def forward(
        self,
        memory: PointMemory,
        voxel_size: float,
        K: torch.Tensor,
        T_wc: torch.Tensor,
        image_stride: int,
        size: tuple[int, int],
        batch_size: int,
    ) -> torch.Tensor | None:
        """Dense (B, C', h, w) features of the projected memory (zeros where nothing lands),
        or None in eval mode when nothing projects into the view.

        Args:
            memory: the point memory level (state after t-1).
            voxel_size: edge of one memory voxel, metres (base voxel x level stride).
            K: (B, 3, 3) and T_wc: (B, 4, 4) of the current frames.
            image_stride: the image level's stride; size: its (h, w).
        """
        grid = project_memory(memory, voxel_size, K, T_wc, image_stride, size)
        if self.dense_eval and not self.training and not torch.is_grad_enabled():
            return None if grid is None else self._dense_forward(grid, batch_size, size)
        h, w = size
        if grid is None:
            if not self.training:
                return None
            # training: both norms still run (on no rows) and a zero map comes out, so that a
            # synchronised batch norm joins the other ranks' collectives, forward and backward
            uniq = torch.zeros((0, 3), dtype=torch.int64, device=K.device)
            empty = self.bn1.weight.new_zeros((0, self.out_channels))
            y = self.bn2(self.bn1(empty).relu())
        else:
            uniq, pooled = grid_sites(grid, size)
            x = SparseConvTensor(pooled, uniq.to(torch.int32).contiguous(), [h, w], batch_size)
            y1 = self.conv1(x)
            y1 = y1.replace_feature(self.bn1(y1.features).relu())
            y = self.bn2(self.conv2(y1).features)
        dense = y.new_zeros((batch_size, h, w, self.out_channels)).index_put(
            (uniq[:, 0], uniq[:, 1], uniq[:, 2]), y
        )
        return dense.permute(0, 3, 1, 2)
