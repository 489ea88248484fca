"""Semantic online benchmark plumbing: splits, per-sequence scoring, the command's outputs."""

from __future__ import annotations

import argparse
import json

import pytest
import torch
from torch import nn

from online3d.data.synth.generate import SynthConfig, generate_dataset
from online3d.eval import benchmark as bench
from online3d.eval.benchmark import SETTINGS
from online3d.eval.sequences import split_sequences
from online3d.models.perception.segmenter import SegmenterOutput


class Oracle(nn.Module):
    """Predicts the ground truth (from the batch's labels): a benchmark row must score 1."""

    num_classes = 20

    def __init__(self, online: bool, noise: bool = False) -> None:
        super().__init__()
        self.online = online
        self.noise = noise

    def new_state(self):
        return None

    def forward(self, batch, state=None) -> SegmenterOutput:
        labels = batch.labels.clamp(min=0)
        if self.noise:  # a wrong class on every other point
            labels = torch.where(torch.arange(len(labels)) % 2 == 0, (labels + 1) % 20, labels)
        logits = torch.nn.functional.one_hot(labels, 20).float() * 10
        return SegmenterOutput(logits, logits, torch.arange(len(labels)))


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    r = tmp_path_factory.mktemp("val")
    cfg = SynthConfig(frames=12, width=64, height=48, speed=(0.2, 0.3))
    generate_dataset(r, 1, seed=5, config=cfg, progress=False)
    return r


def test_split_sequences():
    assert [len(s) for s in split_sequences(12, "number", 5)] == [2, 3, 2, 3, 2]
    assert [list(s) for s in split_sequences(12, "length", 5)] == [list(range(5)),
                                                                  list(range(5, 10))]  # fmt: skip
    assert split_sequences(3, "length", 5) == [range(0, 3)]
    assert sum(len(s) for s in split_sequences(100, "number", 10)) == 100
    with pytest.raises(ValueError):
        split_sequences(5, "bogus", 1)


def test_oracle_scores_one_and_a_wrong_model_less(root, monkeypatch, tmp_path):
    models = {"good": Oracle(True), "sv": Oracle(False), "bad": Oracle(False, noise=True)}
    monkeypatch.setattr(bench, "load_segmenter", lambda run, device="cpu": (models[run], None))
    args = argparse.Namespace(
        method=["Oracle:online=good", "Oracle-SV:sv=sv", "Noisy:sv=bad"], data=str(root),
        points=800, max_scenes=None, keyframe_interval=1, out=str(tmp_path / "b"),
        device="cpu", threads=1, quiet=True, append=False,
    )  # fmt: skip
    assert bench.run_benchmark_command(args) == 0
    res = json.loads((tmp_path / "b.json").read_text())
    assert res["columns"] == [s[0] for s in SETTINGS]
    for col in res["columns"]:
        assert res["results"]["Oracle"][col]["mIoU"] == pytest.approx(1.0)
        assert res["results"]["Oracle-SV"][col]["mIoU"] == pytest.approx(1.0)
        assert res["results"]["Noisy"][col]["mIoU"] < 0.9
    assert (tmp_path / "b.png").stat().st_size > 0
    assert "Oracle" in res["table"]


def test_append_adds_rows_and_refuses_another_protocol(root, monkeypatch, tmp_path):
    models = {"sv": Oracle(False), "bad": Oracle(False, noise=True)}
    monkeypatch.setattr(bench, "load_segmenter", lambda run, device="cpu": (models[run], None))

    def run(methods, points=800, append=True):
        args = argparse.Namespace(
            method=methods, data=str(root), points=points, max_scenes=None, keyframe_interval=1,
            out=str(tmp_path / "b"), device="cpu", threads=1, quiet=True, append=append,
        )  # fmt: skip
        assert bench.run_benchmark_command(args) == 0
        return json.loads((tmp_path / "b.json").read_text())

    run(["A:sv=sv", "B:sv=bad"], append=False)
    res = run(["B:sv=sv", "C:sv=bad"])
    assert list(res["results"]) == ["A", "B", "C"]
    col = res["columns"][0]
    assert res["results"]["B"][col]["mIoU"] == pytest.approx(1.0)  # replaced by the new row
    assert res["results"]["C"][col]["mIoU"] < 0.9
    assert all(n in res["table"] for n in "ABC")
    with pytest.raises(SystemExit, match="num_points"):
        run(["D:sv=sv"], points=500)
    assert list(json.loads((tmp_path / "b.json").read_text())["results"]) == ["A", "B", "C"]
