"""The one preprocessing path: ``Frame`` -> model input.

The data sets (training and evaluation), the benchmarks and the streaming API all call
:func:`preprocess_frame`; nothing else turns frames into tensors. Model-specific steps
(image normalisation, voxelisation) happen inside the models, so this function only depends
on the sampling settings.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Hashable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from PIL import Image

from online3d.data.frame import Frame, InvalidFrameError
from online3d.geometry.camera import pixels_to_world, project_to_pixels
from online3d.geometry.voxel import voxelize_points


@dataclass(frozen=True)
class PreprocessConfig:
    """Point sampling of one frame.

    Attributes:
        num_points: points sampled per frame (paper: 5000 in training, 20000 at test);
            frames with fewer valid pixels keep all of them.
        min_depth: metres; closer measurements are dropped.
        max_depth: metres; farther measurements are dropped.
        image_size: optional (W, H): the colour image is resized to this size for the image
            model (and ``K`` scaled with it), so a camera of another resolution than the
            training data shows objects at the scale the model learnt. Points are always
            lifted from the full-resolution depth.
    """

    num_points: int = 5000
    min_depth: float = 0.1
    max_depth: float = 8.0
    image_size: tuple[int, int] | None = None

    def __post_init__(self) -> None:
        n = self.num_points
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
            raise ValueError(f"PreprocessConfig: num_points must be a positive int, got {n!r}")
        lo, hi = float(self.min_depth), float(self.max_depth)
        if not (math.isfinite(lo) and math.isfinite(hi) and 0 <= lo < hi):
            raise ValueError(
                "PreprocessConfig: need finite 0 <= min_depth < max_depth (metres), got "
                f"min_depth={self.min_depth!r}, max_depth={self.max_depth!r}"
            )
        if self.image_size is not None:
            size = tuple(self.image_size)
            if len(size) != 2 or not all(
                isinstance(v, (int, np.integer)) and not isinstance(v, bool) and v > 0 for v in size
            ):
                raise ValueError(
                    "PreprocessConfig: image_size must be None or (W, H) positive ints, got "
                    f"{self.image_size!r}"
                )


@dataclass
class FrameInput:
    """One preprocessed frame.

    Attributes:
        points: (N, 3) float32 world metres.
        colors: (N, 3) float32 RGB in [0, 1] of each point.
        pixels: (N, 2) float32 (u, v) pixel of each point in the frame's full-size image.
        image: (H, W, 3) uint8 RGB given to the image model (resized if ``image_size``).
        K: (3, 3) float32 intrinsics of ``image``; T_wc: (4, 4) float32 camera-to-world.
        labels: (N,) int64 SCANNET20 index / IGNORE_LABEL, or None without ground truth.
        instances: (N,) int64 instance id (0 = none), or None.
        index: frame index; source: frame source (scene).
    """

    points: torch.Tensor
    colors: torch.Tensor
    pixels: torch.Tensor
    image: torch.Tensor
    K: torch.Tensor
    T_wc: torch.Tensor
    labels: torch.Tensor | None
    instances: torch.Tensor | None
    index: int
    source: str


def preprocess_frame(
    frame: Frame,
    config: PreprocessConfig,
    rng: np.random.Generator | None = None,
    *,
    min_points: int = 0,
) -> FrameInput:
    """Sample the frame's valid pixels, lift them to world points and gather their labels.

    Args:
        frame: a validated frame (a :class:`Frame`, whose construction validated it).
        config: sampling settings.
        rng: random generator for the sample; ``None`` gives a deterministic sample
            (seeded by the frame index), as used by evaluation and streaming.
        min_points: refuse frames with fewer valid depth pixels (depth strictly between
            ``config.min_depth`` and ``config.max_depth``) than this; 0 (default) accepts
            any frame. Streaming passes 1.

    Returns:
        The frame's :class:`FrameInput` (CPU tensors). With ``min_points=0`` a frame without
        any valid depth gives zero points; callers decide whether to skip it.

    Raises:
        InvalidFrameError: ``frame`` is not a :class:`Frame`, or has fewer than
            ``min_points`` valid depth pixels (the message names the frame and the range).
    """
    if not isinstance(frame, Frame):
        raise InvalidFrameError(
            f"preprocess_frame: expected a Frame, got {type(frame).__name__}; build one with "
            "Frame(...) or Frame.from_mapping(...), which validates it"
        )
    depth = frame.depth
    valid = (depth > config.min_depth) & (depth < config.max_depth)
    flat = np.flatnonzero(valid)
    if len(flat) < min_points:
        measured = int(np.count_nonzero(depth > 0))
        raise InvalidFrameError(
            f"frame {frame.name}: field 'depth': {len(flat)} valid depth pixel(s) in "
            f"({config.min_depth:g}, {config.max_depth:g}) m, need at least {min_points} "
            f"({measured} of {depth.size} pixels have a measurement); nothing to perceive"
        )
    if rng is None:
        rng = np.random.default_rng(frame.index)
    if len(flat) > config.num_points:
        flat = np.sort(rng.choice(len(flat), config.num_points, replace=False))
        flat = np.flatnonzero(valid)[flat]
    v, u = np.divmod(flat, frame.width)
    z = depth.reshape(-1)[flat].astype(np.float64)
    K, T = frame.K, frame.T_wc
    world = pixels_to_world(u, v, z, K, T)
    colors = frame.rgb.reshape(-1, 3)[flat].astype(np.float32) / 255.0
    image, K_img = frame.rgb, K
    if config.image_size is not None and tuple(config.image_size) != (frame.width, frame.height):
        w, h = config.image_size
        image = np.asarray(Image.fromarray(frame.rgb).resize((w, h), Image.BILINEAR))
        sx, sy = w / frame.width, h / frame.height
        K_img = K.copy()
        K_img[0] *= sx
        K_img[1] *= sy
        # pixel centres: u' + 0.5 = sx (u + 0.5)
        K_img[0, 2] = sx * (K[0, 2] + 0.5) - 0.5
        K_img[1, 2] = sy * (K[1, 2] + 0.5) - 0.5
    labels = None if frame.semantic is None else torch.from_numpy(frame.semantic.reshape(-1)[flat])
    instances = (
        None
        if frame.instance is None
        else torch.from_numpy(frame.instance.reshape(-1)[flat].astype(np.int64))
    )
    return FrameInput(
        points=torch.from_numpy(world.astype(np.float32)),
        colors=torch.from_numpy(colors),
        pixels=torch.from_numpy(np.stack([u, v], axis=1).astype(np.float32)),
        image=torch.tensor(image),
        K=torch.from_numpy(K_img.astype(np.float32)),
        T_wc=torch.from_numpy(T.astype(np.float32)),
        labels=labels,
        instances=instances,
        index=frame.index,
        source=frame.source,
    )


@dataclass
class Batch:
    """Frames stacked for one forward pass (all images share one resolution).

    Attributes:
        points: (P, 3) float32 world metres, the points of all frames.
        colors: (P, 3) float32.
        batch: (P,) int64 frame (batch item) of each point.
        images: (B, H, W, 3) uint8.
        K: (B, 3, 3); T_wc: (B, 4, 4) float32.
        labels / instances: (P,) int64 or None.
    """

    points: torch.Tensor
    colors: torch.Tensor
    batch: torch.Tensor
    images: torch.Tensor
    K: torch.Tensor
    T_wc: torch.Tensor
    labels: torch.Tensor | None
    instances: torch.Tensor | None
    size: int
    _derived: dict[Hashable, Any] = field(default_factory=dict, init=False, repr=False,
                                          compare=False)  # fmt: skip

    def derived(self, name: Hashable, build: Callable[[], Any]) -> Any:
        """``build()``, computed once per batch in inference: what several models compute
        from the same batch (the segmenter's and the detector's voxelisation and projection
        of the points) is done by the first. Keyed by ``name`` and by the identity and
        version of the batch's tensors, so a tensor replaced or written in place is computed
        afresh; with autograd on (training) it always calls ``build``."""
        if torch.is_grad_enabled():
            return build()
        tensors = (self.points, self.colors, self.batch, self.K, self.T_wc)
        key = (name, tuple((id(t), t._version) for t in tensors))
        if key not in self._derived:
            self._derived[key] = build()
        return self._derived[key]

    def voxels(self, voxel_size: float) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The points voxelised at ``voxel_size`` metres, the models' input: ``(coords (M, 4)
        int32 (b, i, j, k), pooled (M, 3) mean colour - 0.5, inverse (P,) int64 voxel of each
        point)`` (:func:`~online3d.geometry.voxel.voxelize_points`; :meth:`derived`)."""
        return self.derived(("voxels", voxel_size), lambda: voxelize_points(
            self.points, voxel_size, features=self.colors - 0.5, batch=self.batch))

    def pixels(self) -> torch.Tensor:
        """(P, 3) pixel column, row and depth of every point in its frame's image
        (:func:`~online3d.geometry.camera.project_to_pixels`; :meth:`derived`)."""
        return self.derived("pixels", lambda: project_to_pixels(
            self.points, self.K[self.batch], self.T_wc[self.batch]))

    def to(self, device: torch.device | str) -> Batch:
        def mv(t: torch.Tensor | None) -> torch.Tensor | None:
            return None if t is None else t.to(device, non_blocking=True)

        return Batch(
            mv(self.points), mv(self.colors), mv(self.batch), mv(self.images), mv(self.K),
            mv(self.T_wc), mv(self.labels), mv(self.instances), self.size,
        )  # fmt: skip

    def pin_memory(self) -> Batch:
        """A copy in pinned host memory (a data-loader worker's batch, for asynchronous
        copies to a GPU)."""

        def pin(t: torch.Tensor | None) -> torch.Tensor | None:
            return None if t is None else t.pin_memory()

        return Batch(
            pin(self.points), pin(self.colors), pin(self.batch), pin(self.images), pin(self.K),
            pin(self.T_wc), pin(self.labels), pin(self.instances), self.size,
        )  # fmt: skip


def collate(frames: Sequence[FrameInput]) -> Batch:
    """Stack preprocessed frames into a :class:`Batch`."""
    if not frames:
        raise ValueError("collate: no frames")
    shapes = {tuple(f.image.shape) for f in frames}
    if len(shapes) != 1:
        raise ValueError(f"collate: frames have different image sizes {sorted(shapes)}")
    has_labels = all(f.labels is not None for f in frames)
    has_inst = all(f.instances is not None for f in frames)
    return Batch(
        points=torch.cat([f.points for f in frames]),
        colors=torch.cat([f.colors for f in frames]),
        batch=torch.cat(
            [torch.full((len(f.points),), i, dtype=torch.int64) for i, f in enumerate(frames)]
        ),
        images=torch.stack([f.image for f in frames]),
        K=torch.stack([f.K for f in frames]),
        T_wc=torch.stack([f.T_wc for f in frames]),
        labels=torch.cat([f.labels for f in frames]) if has_labels else None,  # type: ignore[misc]
        instances=torch.cat([f.instances for f in frames]) if has_inst else None,  # type: ignore[misc]
        size=len(frames),
    )
