"""The streaming API: ``OnlinePerceiver.step(frame) -> SceneState`` after every frame.

>>> perceiver = OnlinePerceiver.from_checkpoint("runs/semseg_synth_online",
...                                             detector="runs/det_synth_online")  # doctest: +SKIP
>>> for frame in open_sequence("scans/kitchen"):                       # doctest: +SKIP
...     scene = perceiver.step(frame)
...     print(scene.frame_index, len(scene.points), len(scene.boxes), scene.latency_ms)

A perceiver holds a semantic segmenter, a detector, or both (they share the frame's
preprocessing). A frame that fails validation (wrong shapes, NaN or non-rigid pose, no valid
depth) is reported in the returned state (``skipped`` / ``reason``) and leaves the memories,
the fused scene and the box history exactly as they were; so does an error inside a model.
"""

from __future__ import annotations

import time
import warnings
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from online3d.data.frame import Frame, InvalidFrameError
from online3d.data.preprocess import PreprocessConfig, collate, preprocess_frame
from online3d.models.heads.box_fusion import BoxFusion
from online3d.models.heads.semantic_fusion import SemanticFusion
from online3d.models.perception.detector import Detector
from online3d.models.perception.segmenter import SemanticSegmenter


def _empty(shape: tuple[int, ...], dtype: type = np.float32) -> np.ndarray:
    return np.zeros(shape, dtype=dtype)


@dataclass
class SceneState:
    """What the scene observed so far contains, after one step.

    Attributes:
        points: (M, 3) float32 world metres, one per fused 2 cm voxel.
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
    """

    points: np.ndarray
    colors: np.ndarray
    labels: np.ndarray
    scores: np.ndarray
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
        box_threshold: score below which per-frame boxes are dropped before fusion.
    """

    def __init__(
        self,
        model: SemanticSegmenter | None,
        preprocess: PreprocessConfig | None = None,
        device: str | torch.device = "cpu",
        fusion_voxel: float = 0.02,
        detector: Detector | None = None,
        box_threshold: float = 0.1,
    ) -> None:
        if model is None and detector is None:
            raise ValueError("OnlinePerceiver needs a segmenter, a detector or both")
        self.device = torch.device(device)
        self.model = None if model is None else model.to(self.device).eval()
        self.detector = None if detector is None else detector.to(self.device).eval()
        self.preprocess = preprocess or PreprocessConfig(num_points=20000)
        classes = 1 if model is None else model.num_classes
        self.fusion = SemanticFusion(classes, fusion_voxel)
        self.state = None if model is None else model.new_state()
        self.det_state = None if detector is None else detector.new_state()
        self.boxes = BoxFusion()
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
    ) -> OnlinePerceiver:
        """Build from run folders written by ``online3d train`` (segmenter and / or detector).

        ``single_view``: use the runs' models without their adapters (online runs trained
        with ``train.adapters_only`` contain their single-view models unchanged).
        """
        from online3d.eval.detection_eval import load_detector
        from online3d.eval.evaluate import load_segmenter

        model = cfg = det = None
        if path is not None:
            model, cfg = load_segmenter(path, device, single_view)
        if detector is not None:
            det, det_cfg = load_detector(detector, device, single_view)
            cfg = cfg or det_cfg
        if cfg is None:
            raise ValueError("from_checkpoint: give a segmenter run, a detector run or both")
        from online3d.eval.sequences import eval_preprocess

        pre = eval_preprocess(cfg.data.test, num_points)
        return cls(model, pre, device, detector=det)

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
            return Frame(**frame)
        raise TypeError(f"step() takes a Frame or a mapping of Frame fields, got {type(frame)}")

    def _scene(
        self,
        index: int,
        latency: float,
        skipped: bool = False,
        reason: str = "",
        frame: tuple[torch.Tensor, torch.Tensor] | None = None,
    ) -> SceneState:
        hist = None
        if self.detector is not None:
            b = self.boxes
            hist = (b.boxes.numpy(), b.scores.numpy(), b.classes.numpy())
        labels = self.fusion.labels().numpy()
        if self.model is None:
            labels = np.full(len(labels), -1, dtype=np.int64)
        state = SceneState(
            points=self.fusion.points().numpy(),
            colors=self.fusion.colors().numpy(),
            labels=labels,
            scores=self.fusion.scores.numpy(),
            frame_index=index,
            step=self.steps,
            latency_ms=latency,
            skipped=skipped,
            reason=reason,
            frame_points=None if frame is None else frame[0].numpy(),
            frame_scores=None if frame is None else frame[1].numpy(),
        )
        if hist is not None:
            state.boxes, state.box_scores, state.box_classes = hist
        return state

    def step(self, frame: Frame | Mapping[str, Any]) -> SceneState:
        """Process one frame and return the scene so far."""
        index = -1
        try:
            if isinstance(frame, Mapping):
                index = int(frame.get("index", -1))
            f = self._coerce(frame)
            index = f.index
            inp = preprocess_frame(f, self.preprocess, None)
            if len(inp.points) == 0:
                raise InvalidFrameError(f"frame {f.name}: field 'depth': no valid depth pixel")
        except (InvalidFrameError, ValueError, TypeError) as e:
            warnings.warn(f"online3d: skipped frame {index}: {e}", stacklevel=2)
            return self._scene(index, 0.0, skipped=True, reason=str(e))
        snaps = [None if s is None else s.snapshot() for s in (self.state, self.det_state)]
        t0 = time.perf_counter()
        scores = det = None
        try:
            with torch.no_grad():
                batch = collate([inp]).to(self.device)
                if self.model is not None:
                    scores = self.model(batch, self.state).logits.softmax(1).cpu()
                if self.detector is not None:
                    out = self.detector(batch, self.det_state)
                    det = self.detector.predict(out, self.box_threshold)[0]
            if self.device.type == "cuda":
                torch.cuda.synchronize(self.device)
        except Exception:
            for s, snap in zip((self.state, self.det_state), snaps, strict=True):
                if s is not None:
                    s.restore(snap)
            raise
        if scores is None:
            scores = torch.zeros((len(inp.points), 1))
        self.fusion.update(inp.points, scores, inp.colors)
        if det is not None:
            self.boxes.update(*(t.cpu() for t in det))
        self.steps += 1
        latency = 1000 * (time.perf_counter() - t0)
        return self._scene(index, latency, frame=(inp.points, scores) if self.model else None)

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
        for mine, key in ((self.state, "memory"), (self.det_state, "det_memory")):
            if (state.get(key) is None) != (mine is None):
                raise ValueError(f"saved stream state and perceiver disagree on {key!r}")
            if mine is not None:
                mine.load_state_dict(state[key])
        self.fusion.load_state_dict(state["fusion"])
        self.boxes.load_state_dict(state["boxes"])
        self.steps = int(state["steps"])
