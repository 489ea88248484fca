"""The streaming API: ``OnlinePerceiver.step(frame) -> SceneState`` after every frame.

>>> perceiver = OnlinePerceiver.from_checkpoint("runs/semseg_online")  # doctest: +SKIP
>>> for frame in open_sequence("scans/kitchen"):                       # doctest: +SKIP
...     scene = perceiver.step(frame)
...     print(scene.frame_index, len(scene.points), scene.latency_ms)

A frame that fails validation (wrong shapes, NaN or non-rigid pose, no valid depth) is
reported in the returned state (``skipped`` / ``reason``) and leaves the memory and the fused
scene exactly as they were. An error inside the model restores the previous state too.
"""

from __future__ import annotations

import time
import warnings
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from online3d.data.frame import Frame, InvalidFrameError
from online3d.data.preprocess import PreprocessConfig, collate, preprocess_frame
from online3d.models.heads.semantic_fusion import SemanticFusion
from online3d.models.perception.segmenter import SemanticSegmenter


@dataclass
class SceneState:
    """What the scene observed so far contains, after one step.

    Attributes:
        points: (M, 3) float32 world metres, one per fused 2 cm voxel.
        colors: (M, 3) float32 RGB in [0, 1].
        labels: (M,) int64 SCANNET20 class per point.
        scores: (M, C) float32 fused class scores.
        frame_index: index of the frame of this step; step: steps processed (skips excluded).
        latency_ms: wall time of this step (0 for a skipped frame).
        skipped: the frame was rejected; reason: why.
        frame_points: (P, 3) this step's sampled points; frame_scores: (P, C) their class
            scores (before fusion); empty for a skipped frame.
    """

    points: np.ndarray
    colors: np.ndarray
    labels: np.ndarray
    scores: np.ndarray
    frame_index: int
    step: int
    latency_ms: float
    skipped: bool = False
    reason: str = ""
    frame_points: np.ndarray | None = None
    frame_scores: np.ndarray | None = None


class OnlinePerceiver:
    """Online semantic perception of a posed RGB-D stream.

    Args:
        model: a :class:`SemanticSegmenter` (online, or single-view: then only the prediction
            fusion carries information across frames).
        preprocess: point sampling (default 20k points, the paper's test setting).
        device: ``"cpu"`` or ``"cuda"``.
        fusion_voxel: prediction-fusion voxel edge, metres (paper 2 cm).
    """

    def __init__(
        self,
        model: SemanticSegmenter,
        preprocess: PreprocessConfig | None = None,
        device: str | torch.device = "cpu",
        fusion_voxel: float = 0.02,
    ) -> None:
        self.device = torch.device(device)
        self.model = model.to(self.device).eval()
        self.preprocess = preprocess or PreprocessConfig(num_points=20000)
        self.fusion = SemanticFusion(model.num_classes, fusion_voxel)
        self.state = model.new_state()
        self.steps = 0

    @classmethod
    def from_checkpoint(
        cls, path: str | Path, device: str = "cpu", num_points: int | None = None
    ) -> OnlinePerceiver:
        """Build from a run folder written by ``online3d train``."""
        from online3d.eval.evaluate import load_segmenter

        model, cfg = load_segmenter(path, device)
        pre = PreprocessConfig(
            num_points=num_points or cfg.data.test.num_points,
            min_depth=cfg.data.test.min_depth,
            max_depth=cfg.data.test.max_depth,
        )
        return cls(model, pre, device)

    def reset(self) -> None:
        """Start a new scene: clear memory and fused predictions."""
        self.fusion.reset()
        if self.state is not None:
            self.state.reset()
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
        return SceneState(
            points=self.fusion.points().numpy(),
            colors=self.fusion.colors().numpy(),
            labels=self.fusion.labels().numpy(),
            scores=self.fusion.scores.numpy(),
            frame_index=index,
            step=self.steps,
            latency_ms=latency,
            skipped=skipped,
            reason=reason,
            frame_points=None if frame is None else frame[0].numpy(),
            frame_scores=None if frame is None else frame[1].numpy(),
        )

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
        snapshot = None if self.state is None else self.state.snapshot()
        t0 = time.perf_counter()
        try:
            with torch.no_grad():
                out = self.model(collate([inp]).to(self.device), self.state)
                scores = out.logits.softmax(1).cpu()
            if self.device.type == "cuda":
                torch.cuda.synchronize(self.device)
        except Exception:
            if snapshot is not None:
                self.state.restore(snapshot)
            raise
        self.fusion.update(inp.points, scores, inp.colors)
        self.steps += 1
        latency = 1000 * (time.perf_counter() - t0)
        return self._scene(index, latency, frame=(inp.points, scores))

    def scene(self) -> SceneState:
        """The current fused scene (as after the last processed frame)."""
        return self._scene(-1, 0.0)

    def state_dict(self) -> dict[str, Any]:
        """Everything needed to pause a stream and resume it later (memory + fused scene)."""
        return {
            "steps": self.steps,
            "memory": None if self.state is None else self.state.state_dict(),
            "fusion": self.fusion.state_dict(),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        if (state["memory"] is None) != (self.state is None):
            raise ValueError("saved stream state and model disagree on having adapters")
        if self.state is not None:
            self.state.load_state_dict(state["memory"])
        self.fusion.load_state_dict(state["fusion"])
        self.steps = int(state["steps"])
