"""The streaming API: ``OnlinePerceiver.step(frame) -> SceneState`` after every frame.

>>> perceiver = OnlinePerceiver.from_checkpoint("runs/semseg_synth_online",
...                                             detector="runs/det_synth_online")  # doctest: +SKIP
>>> for frame in open_sequence("scans/kitchen"):                       # doctest: +SKIP
...     scene = perceiver.step(frame)
...     print(scene.frame_index, len(scene.points), len(scene.boxes), scene.latency_ms)

A perceiver holds a semantic segmenter, a detector or an instance model (whose boxes take the
detector's place), or a segmenter with one of the other two (they share the frame's
preprocessing). A frame that fails validation (wrong shapes, NaN or non-rigid pose, no valid
depth) is reported in the returned state (``skipped`` / ``reason``) and leaves the memories,
the fused scene and the box history exactly as they were; so does an error inside a model.
"""

from __future__ import annotations

import time
import warnings
from collections.abc import Mapping
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
import torch

from online3d.allocator import tune_allocator
from online3d.data.frame import Frame, InvalidFrameError
from online3d.data.preprocess import PreprocessConfig, collate, preprocess_frame
from online3d.factory.runs import (
    load_detector,
    load_instance_segmenter,
    load_segmenter,
    run_preprocess,
)
from online3d.models.adapters.memory import PointMemory
from online3d.models.heads.box_fusion import BoxFusion
from online3d.models.heads.semantic_fusion import FusionSnapshot, SemanticFusion
from online3d.models.perception.detector import Detector
from online3d.models.perception.instance import InstanceSegmenter, InstanceState, masks_on_points
from online3d.models.perception.segmenter import SemanticSegmenter
from online3d.shipped import NAMES as SHIPPED_NAMES
from online3d.shipped import describe_names, shipped_path


def _empty(shape: tuple[int, ...], dtype: type = np.float32) -> np.ndarray:
    return np.zeros(shape, dtype=dtype)


class NonFiniteOutputError(RuntimeError):
    """A model produced NaN or inf: the step is refused and the stream state restored."""


@dataclass(frozen=True)
class InstanceSource:
    """What a step's instances are computed from, kept by reference (memories replace, never
    mutate, their tensors): the instance model, its seg-feats memory after the step and the
    fused scene boxes. The mask stage runs only when a state's instances are first read."""

    model: InstanceSegmenter
    seg: tuple[torch.Tensor, torch.Tensor, torch.Tensor]
    boxes: torch.Tensor
    scores: torch.Tensor
    classes: torch.Tensor

    @torch.no_grad()
    def instances(self, points: np.ndarray) -> tuple[np.ndarray, ...]:
        """(ids (M,) int64 per point, -1 = none; scores (R,); classes (R,); boxes (R, 6);
        masks (R, M) bool) of the fused boxes' masks read out on ``points`` (M, 3) world
        metres. The masks may overlap (TD3D's); ``ids`` gives a point of several masks to
        the best-scored one."""
        m = self.model
        dev = self.seg[1].device
        mem = PointMemory(m.seg.out_channels, max(len(self.seg[0]), 1), max(len(self.seg[0]), 1))
        mem.coords, mem.features, mem.timestamps = self.seg
        pred, world = m.scene_instances(
            InstanceState(None, mem), 0, self.boxes.to(dev), self.scores.to(dev),
            self.classes.to(dev),
        )  # fmt: skip
        masks = masks_on_points(pred.masks, world, torch.tensor(points), m.detector.voxel_size)
        masks = masks.cpu()
        ids = torch.full((len(points),), -1, dtype=torch.int64)
        for r in range(len(masks) - 1, -1, -1):  # by descending score: the best one last
            ids[masks[r]] = r
        return (ids.numpy(), pred.scores.cpu().numpy().astype(np.float32),
                pred.classes.cpu().numpy().astype(np.int64),
                pred.boxes.cpu().numpy().astype(np.float32), masks.numpy())  # fmt: skip


@dataclass
class SceneState:
    """What the scene observed so far contains, after one step.

    The fused arrays are read lazily from an immutable snapshot of the scene map, so taking a
    state costs nothing per step, and a state kept from step t never changes afterwards
    (later steps copy what they change). Each array is built on first access and cached.

    Attributes:
        scene: the immutable :class:`FusionSnapshot` the arrays below are read from;
            has_labels: whether the perceiver has a segmenter (else ``labels`` is all -1).
        points: (M, 3) float32 world metres, one per fused 2 cm voxel (in the stream's world:
            a gravity-aligned reader's, see ``GravityAligned.T_align``).
        colors: (M, 3) float32 RGB in [0, 1].
        labels: (M,) int64 SCANNET20 class per point (-1 without a segmenter).
        scores: (M, C) float32 fused class scores.
        boxes: (K, 6) float32 fused scene boxes ``(xmin, ymin, zmin, xmax, ymax, zmax)``;
            box_scores: (K,); box_classes: (K,) SCANNET18 index. Empty without a detector.
        frame_index: index of the frame of this step; step: steps processed (skips excluded).
        latency_ms: wall time of this step (0 for a skipped frame).
        skipped: the frame was rejected; reason: why.
        frame_points: (P, 3) this step's sampled points; frame_scores: (P, C) their class
            scores before fusion (None for a skipped frame or without a segmenter).
        instances: where the instance arrays come from (None without an instance model);
            has_instances tells whether there is one.
        instance_masks: (R, M) bool mask of each instance over the fused points; masks may
            overlap (TD3D's, what the instance benchmark scores).
        instance_ids: (M,) int64 instance of each fused point (row of the arrays below),
            -1 = none, for display: a point of several masks goes to the best-scored one.
        instance_scores: (R,) float32; instance_classes: (R,) int64 SCANNET18;
            instance_boxes: (R, 6) float32 metres: the instances by descending score (each
            a fused box whose mask kept voxels). Computed on first access (the mask stage
            on the fused boxes over the seg-feats memory), then cached.
    """

    scene: FusionSnapshot
    has_labels: bool
    frame_index: int
    step: int
    latency_ms: float
    boxes: np.ndarray = field(default_factory=lambda: _empty((0, 6)))
    box_scores: np.ndarray = field(default_factory=lambda: _empty((0,)))
    box_classes: np.ndarray = field(default_factory=lambda: _empty((0,), np.int64))
    skipped: bool = False
    reason: str = ""
    frame_points: np.ndarray | None = None
    frame_scores: np.ndarray | None = None
    instances: InstanceSource | None = None

    @property
    def has_instances(self) -> bool:
        return self.instances is not None

    @cached_property
    def _instance_arrays(self) -> tuple[np.ndarray, ...]:
        if self.instances is None:
            return (np.full(self.scene.rows, -1, dtype=np.int64), _empty((0,)),
                    _empty((0,), np.int64), _empty((0, 6)),
                    np.zeros((0, self.scene.rows), dtype=bool))  # fmt: skip
        return tuple(_readonly(a) for a in self.instances.instances(self.points))

    @property
    def instance_ids(self) -> np.ndarray:
        return self._instance_arrays[0]

    @property
    def instance_scores(self) -> np.ndarray:
        return self._instance_arrays[1]

    @property
    def instance_classes(self) -> np.ndarray:
        return self._instance_arrays[2]

    @property
    def instance_boxes(self) -> np.ndarray:
        return self._instance_arrays[3]

    @property
    def instance_masks(self) -> np.ndarray:
        return self._instance_arrays[4]

    @cached_property
    def points(self) -> np.ndarray:
        return _readonly(self.scene.points().numpy())

    @cached_property
    def colors(self) -> np.ndarray:
        return _readonly(self.scene.colors().numpy())

    @cached_property
    def labels(self) -> np.ndarray:
        if not self.has_labels:
            return _readonly(np.full(self.scene.rows, -1, dtype=np.int64))
        return _readonly(self.scene.labels().numpy())

    @cached_property
    def scores(self) -> np.ndarray:
        return _readonly(self.scene.scores.numpy())

    @property
    def num_points(self) -> int:
        """M, the number of fused voxels (without building any array)."""
        return self.scene.rows


def _readonly(a: np.ndarray) -> np.ndarray:
    a.flags.writeable = False
    return a


def _frame_index(frame: object) -> int:
    """Best-effort index of a raw input, for messages about frames that fail validation."""
    value = getattr(frame, "index", None)
    if isinstance(frame, Mapping):
        value = frame.get("index", -1)
    try:
        return int(value)  # type: ignore[arg-type]
    except (TypeError, ValueError, OverflowError):
        return -1


M = TypeVar("M", bound=torch.nn.Module)


def _for_inference(model: M, device: torch.device) -> M:
    """``model`` on ``device`` in eval mode; on the CPU its image convolutions' weights go
    channels-last (oneDNN then runs the image networks in that layout, which was faster in a
    micro-timing here; the sparse layers' 5D weights are untouched)."""
    model = model.to(device).eval()
    if device.type == "cpu":
        for m in model.modules():
            if isinstance(m, torch.nn.Conv2d):
                m.weight.data = m.weight.data.contiguous(memory_format=torch.channels_last)
    return model


class OnlinePerceiver:
    """Online perception of a posed RGB-D stream.

    Args:
        model: a :class:`SemanticSegmenter` (online, or single-view: then only the prediction
            fusion carries information across frames), or None.
        preprocess: point sampling (default 20k points, the paper's test setting).
        device: ``"cpu"`` or ``"cuda"``.
        fusion_voxel: prediction-fusion voxel edge, metres (paper 2 cm).
        detector: an optional :class:`Detector`; its boxes are fused across frames with
            :class:`BoxFusion` (paper: IoU 0.5, delta 0.03).
        instances: an optional :class:`InstanceSegmenter` (TD3D-SV or online) in place of
            ``detector``: its boxes are fused the same way (the paper keeps instances across
            frames by 3D NMS on their boxes) and every state carries the instances of the
            fused boxes, their masks read from the seg-feats memory on the fused points.
        box_threshold: score below which per-frame boxes are dropped before fusion.
        max_scene_voxels: optional bound on the fused scene map: past it, the voxels
            farthest from the current camera are dropped (see :class:`SemanticFusion`).
    """

    def __init__(
        self,
        model: SemanticSegmenter | None,
        preprocess: PreprocessConfig | None = None,
        device: str | torch.device = "cpu",
        fusion_voxel: float = 0.02,
        detector: Detector | None = None,
        box_threshold: float = 0.1,
        max_scene_voxels: int | None = None,
        instances: InstanceSegmenter | None = None,
    ) -> None:
        if model is None and detector is None and instances is None:
            raise ValueError("OnlinePerceiver needs a segmenter, a detector or an instance model")
        if detector is not None and instances is not None:
            raise ValueError(
                "OnlinePerceiver: give a detector or an instance model, not both (the instance "
                "model's boxes are the detection output)"
            )
        tune_allocator()  # freed step buffers stay mapped (online3d.allocator)
        self.device = torch.device(device)
        self.model = None if model is None else _for_inference(model, self.device)
        self.detector = None if detector is None else _for_inference(detector, self.device)
        self.instances = None if instances is None else _for_inference(instances, self.device)
        self.preprocess = preprocess or PreprocessConfig(num_points=20000)
        classes = 1 if model is None else model.num_classes
        self.fusion = SemanticFusion(classes, fusion_voxel, max_scene_voxels)
        self.state = None if model is None else model.new_state()
        self.det_state: Any = None
        if detector is not None:
            self.det_state = detector.new_state()
        elif instances is not None:
            self.det_state = instances.new_state()
        self.boxes = BoxFusion() if instances is None else instances.box_fusion()
        self.box_threshold = box_threshold
        self.steps = 0

    @classmethod
    def from_checkpoint(
        cls,
        path: str | Path | None,
        device: str = "cpu",
        num_points: int | None = None,
        detector: str | Path | None = None,
        single_view: bool = False,
        max_scene_voxels: int | None = None,
        instances: str | Path | None = None,
    ) -> OnlinePerceiver:
        """Build from run folders written by ``online3d train`` (a segmenter, and a detector or
        an instance model).

        ``single_view``: use the runs' models without their adapters (online runs trained
        with ``train.adapters_only`` contain their single-view models unchanged).
        """
        model = cfg = det = inst = None
        if path is not None:
            model, cfg = load_segmenter(path, device, single_view)
        if detector is not None:
            det, det_cfg = load_detector(detector, device, single_view)
            cfg = cfg or det_cfg
        if instances is not None:
            inst, inst_cfg = load_instance_segmenter(instances, device, single_view)
            cfg = cfg or inst_cfg
        if cfg is None:
            raise ValueError("from_checkpoint: give a segmenter run, a detector run or both")
        pre = run_preprocess(cfg.data.test, num_points)
        return cls(model, pre, device, detector=det, max_scene_voxels=max_scene_voxels,
                   instances=inst)  # fmt: skip

    @classmethod
    def from_pretrained(
        cls,
        *names: str,
        single_view: bool = False,
        device: str = "cpu",
        num_points: int | None = None,
        max_scene_voxels: int | None = None,
    ) -> OnlinePerceiver:
        """The shipped models by name: ``"semantic"``, ``"detection"``, ``"instance"`` (default
        ``semantic`` and ``detection``; ``instance`` replaces ``detection``, whose boxes it
        gives too). ``single_view``: their single-view models (MkNet-SV, FCAF3D-SV, TD3D-SV).
        ``online3d models`` lists them. They are trained on generated rooms (SynthRooms), not
        on real scans: see README.

        Raises:
            ValueError: an unknown name (the message lists the shipped ones), or detection
                and instance together.
        """
        names = names or ("semantic", "detection")
        unknown = [n for n in names if n not in SHIPPED_NAMES]
        if unknown:
            raise ValueError(f"from_pretrained: {unknown} unknown; the shipped models are "
                             f"{describe_names()}")  # fmt: skip
        if "detection" in names and "instance" in names:
            raise ValueError("from_pretrained: give detection or instance, not both (the "
                             "instance model's boxes are the detection output)")  # fmt: skip

        def path(name: str) -> Path | None:
            return shipped_path(name) if name in names else None

        return cls.from_checkpoint(
            path("semantic"), device, num_points, detector=path("detection"),
            single_view=single_view, max_scene_voxels=max_scene_voxels,
            instances=path("instance"),
        )  # fmt: skip

    def reset(self) -> None:
        """Start a new scene: clear memories, fused predictions and the box history."""
        self.fusion.reset()
        self.boxes.reset()
        for s in (self.state, self.det_state):
            if s is not None:
                s.reset()
        self.steps = 0

    def _coerce(self, frame: Frame | Mapping[str, Any]) -> Frame:
        if isinstance(frame, Frame):
            return frame
        if isinstance(frame, Mapping):
            return Frame.from_mapping(frame)  # InvalidFrameError for unknown / missing keys
        raise InvalidFrameError(
            f"step() takes a Frame or a mapping of Frame fields, got {type(frame).__name__}"
        )

    def _scene(
        self,
        index: int,
        latency: float,
        skipped: bool = False,
        reason: str = "",
        frame: tuple[torch.Tensor, torch.Tensor] | None = None,
    ) -> SceneState:
        state = SceneState(
            scene=self.fusion.snapshot(),
            has_labels=self.model is not None,
            frame_index=index,
            step=self.steps,
            latency_ms=latency,
            skipped=skipped,
            reason=reason,
            frame_points=None if frame is None else frame[0].numpy().copy(),
            frame_scores=None if frame is None else frame[1].numpy().copy(),
        )
        if self.detector is not None or self.instances is not None:
            b = self.boxes
            state.boxes = b.boxes.numpy().copy()
            state.box_scores = b.scores.numpy().copy()
            state.box_classes = b.classes.numpy().copy()
        if self.instances is not None:
            seg = self.det_state.seg
            b = self.boxes
            state.instances = InstanceSource(
                self.instances, (seg.coords, seg.features, seg.timestamps),
                b.boxes.clone(), b.scores.clone(), b.classes.clone(),
            )  # fmt: skip
        return state

    def step(self, frame: Frame | Mapping[str, Any]) -> SceneState:
        """Process one frame and return the scene so far.

        All or nothing: the memories, the fused scene, the box history and the step counter
        change only when every stage succeeded. A frame that fails validation
        (:class:`InvalidFrameError`) is skipped and reported in the returned state; any other
        error (including :class:`NonFiniteOutputError` for NaN / inf model outputs) is
        raised with the whole state as before the call.
        """
        index = _frame_index(frame)
        try:
            f = self._coerce(frame)
            index = f.index
            inp = preprocess_frame(f, self.preprocess, None, min_points=1)
        except InvalidFrameError as e:
            warnings.warn(f"online3d: skipped frame {index}: {e}", stacklevel=2)
            return self._scene(index, 0.0, skipped=True, reason=str(e))
        snaps = [None if s is None else s.snapshot() for s in (self.state, self.det_state)]
        box_snap = self.boxes.snapshot()
        t0 = time.perf_counter()
        scores = det = None
        try:
            with torch.no_grad():
                batch = collate([inp]).to(self.device)
                if self.model is not None:
                    scores = self.model(batch, self.state).logits.softmax(1).cpu()
                    _check_finite("segmenter class scores", scores)
                if self.detector is not None:
                    out = self.detector(batch, self.det_state)
                    for lvl in out.levels:
                        for name in ("cls_logits", "centerness", "distances"):
                            _check_finite(f"detector {name}", getattr(lvl, name))
                    det = tuple(t.cpu() for t in self.detector.predict(out, self.box_threshold)[0])
                    _check_finite("detector boxes", det[0])
                    _check_finite("detector box scores", det[1])
                if self.instances is not None:
                    det = self._instance_boxes(batch)
            if self.device.type == "cuda":
                torch.cuda.synchronize(self.device)
            if scores is None:
                scores = torch.zeros((len(inp.points), 1))
            fused = self.fusion.prepare(inp.points, scores, inp.colors, inp.T_wc[:3, 3])
            if det is not None:
                self.boxes.update(*det)
        except BaseException:
            for s, snap in zip((self.state, self.det_state), snaps, strict=True):
                if s is not None:
                    s.restore(snap)
            self.boxes.restore(box_snap)
            raise
        self.fusion.commit(fused)
        self.steps += 1
        latency = 1000 * (time.perf_counter() - t0)
        return self._scene(index, latency, frame=(inp.points, scores) if self.model else None)

    def _instance_boxes(self, batch: Any) -> tuple[torch.Tensor, ...]:
        """One instance-model step (memories updated): the frame's proposal boxes."""
        assert self.instances is not None
        out = self.instances(batch, self.det_state)
        for lvl in out.detection.levels:
            for name in ("cls_logits", "centerness", "distances"):
                _check_finite(f"instance model {name}", getattr(lvl, name))
        _check_finite("instance model seg feats", out.seg.features)
        det = self.instances.frame_boxes(out, self.box_threshold)[0]
        return tuple(t.cpu() for t in det)

    def scene(self) -> SceneState:
        """The current fused scene (as after the last processed frame)."""
        return self._scene(-1, 0.0)

    def state_dict(self) -> dict[str, Any]:
        """Everything needed to pause a stream and resume it later."""
        return {
            "steps": self.steps,
            "memory": None if self.state is None else self.state.state_dict(),
            "det_memory": None if self.det_state is None else self.det_state.state_dict(),
            "fusion": self.fusion.state_dict(),
            "boxes": self.boxes.state_dict(),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Resume a stream saved with :meth:`state_dict` (validated; all or nothing)."""
        for mine, key in ((self.state, "memory"), (self.det_state, "det_memory")):
            if (state.get(key) is None) != (mine is None):
                raise ValueError(f"saved stream state and perceiver disagree on {key!r}")
        snaps = [None if s is None else s.snapshot() for s in (self.state, self.det_state)]
        fusion = SemanticFusion(self.fusion.num_classes, self.fusion.voxel_size,
                                self.fusion.max_voxels)  # fmt: skip
        boxes = self.boxes.fresh()
        try:
            for mine, key in ((self.state, "memory"), (self.det_state, "det_memory")):
                if mine is not None:
                    mine.load_state_dict(state[key])
            fusion.load_state_dict(state["fusion"])
            boxes.load_state_dict(state["boxes"])
            steps = int(state["steps"])
        except BaseException:
            for s, snap in zip((self.state, self.det_state), snaps, strict=True):
                if s is not None:
                    s.restore(snap)
            raise
        self.fusion, self.boxes, self.steps = fusion, boxes, steps


def _check_finite(what: str, t: torch.Tensor) -> None:
    if t.numel() and not bool(torch.isfinite(t).all()):
        bad = int((~torch.isfinite(t)).sum())
        raise NonFiniteOutputError(
            f"online3d: the {what} contain {bad} NaN / inf values; the step was refused and "
            "the stream state is unchanged (check the model weights and the input frame)"
        )
