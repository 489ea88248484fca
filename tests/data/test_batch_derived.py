"""Batch.derived: what two models compute from one batch, computed once in inference."""

from __future__ import annotations

import itertools

import numpy as np
import torch

from online3d.data.preprocess import Batch


def _batch() -> Batch:
    g = torch.Generator().manual_seed(0)
    return Batch(points=torch.rand(50, 3, generator=g), colors=torch.rand(50, 3, generator=g),
                 batch=torch.zeros(50, dtype=torch.long), images=torch.zeros(1, 4, 4, 3),
                 K=torch.eye(3)[None], T_wc=torch.eye(4)[None], labels=None, instances=None,
                 size=1)  # fmt: skip


def test_computed_once_again_after_an_in_place_write_and_always_with_autograd() -> None:
    b, calls = _batch(), []

    def build() -> torch.Tensor:
        calls.append(1)
        return b.points.sum()

    with torch.no_grad():
        first = b.derived("x", build)
        assert b.derived("x", build) is first and len(calls) == 1
        b.points.mul_(2.0)  # the points changed: computed afresh
        assert float(b.derived("x", build)) == 2 * float(first) and len(calls) == 2
        b.derived("y", build)  # another name
        assert len(calls) == 3
    b.derived("x", build)
    b.derived("x", build)
    assert len(calls) == 5  # with autograd on, never kept


def test_perceiver_outputs_are_those_of_separate_computations(monkeypatch) -> None:
    """The shipped segmenter and detector share one voxelisation and projection per step;
    their outputs equal those of each computing its own."""
    from online3d.data.synth.generate import SynthConfig, SynthScene
    from online3d.perceiver import OnlinePerceiver
    from online3d.shipped import shipped_path

    frames = list(itertools.islice(
        SynthScene.sample(3, 0, SynthConfig(frames=3, speed=(0.05, 0.2))).frames(), 3))

    def run() -> list:
        p = OnlinePerceiver.from_checkpoint(shipped_path("semantic"), num_points=4000,
                                            detector=shipped_path("detection"))  # fmt: skip
        return [p.step(f) for f in frames]

    shared = run()
    monkeypatch.setattr(Batch, "derived", lambda self, name, build: build())
    separate = run()
    for a, b in zip(shared, separate, strict=True):
        assert np.array_equal(a.labels, b.labels) and len(a.labels) > 0
        assert np.array_equal(np.asarray(a.boxes), np.asarray(b.boxes)) and len(a.boxes) > 0
