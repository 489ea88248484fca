"""Instance model training through ``train_detection`` (task "instance"): stage 1 lowers the
loss with the mask stage on, stage 2 with ``adapters_only`` moves the adapters alone."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from online3d.config import (
    DataConfig,
    ExperimentConfig,
    TrainConfig,
    detector_adapter_config,
    instance_small_config,
    replace,
)
from online3d.data.preprocess import PreprocessConfig
from online3d.data.synth.generate import SynthConfig, generate_dataset
from online3d.eval.benchmark import Method
from online3d.eval.instance_benchmark import run_instance_benchmark, run_instance_benchmark_command
from online3d.factory.runs import load_instance_segmenter
from online3d.train.detection import train_detection


@pytest.fixture(scope="module")
def data_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("inst_train") / "synth"
    generate_dataset(root, 2, 0, SynthConfig(frames=6, width=80, height=60, point_spacing=0.05),
                     progress=False)  # fmt: skip
    return root


def _config(root: Path, adapters: bool = False, **train: object) -> ExperimentConfig:
    inst = instance_small_config(width=8, adapters=detector_adapter_config() if adapters else None)
    det = replace(inst.detector, voxel_size=0.05, head=replace(inst.detector.head, prune_k=500))
    data = DataConfig(
        train_root=str(root), val_root=str(root), train=PreprocessConfig(num_points=1500),
        test=PreprocessConfig(num_points=1500), min_box_points=30, clip_length=2, clip_gap=1,
    )  # fmt: skip
    base = dict(stage=1, steps=14, batch_size=2, lr=1e-2, weight_decay=1e-4, log_every=1,
                scheduler="constant", checkpoint_every=1000, num_threads=1)  # fmt: skip
    base.update(train)
    return ExperimentConfig(name="inst_test", task="instance", instance=replace(inst, detector=det),
                            data=data, train=TrainConfig(**base))  # type: ignore[arg-type]  # fmt: skip


def _log(run: Path) -> list[dict]:
    return [json.loads(line) for line in (run / "log.jsonl").read_text().splitlines()]


def test_stage1_lowers_the_loss_and_trains_the_mask_stage(data_root: Path, tmp_path: Path):
    torch.manual_seed(0)
    train_detection(_config(data_root, steps=30), tmp_path / "sv", progress=False)
    log = [r for r in _log(tmp_path / "sv") if "loss" in r]
    # steps whose samples give the head no positive location are background-only (loss near
    # 0): compare the detection losses of the steps with positives, and the mask loss of the
    # steps with training ROIs (proposals appear once the boxes overlap their GT)
    det = [r["cls"] + r["box"] + r["centerness"] for r in log if r["box"] > 0]
    assert len(det) >= 6, log
    assert sum(det[-3:]) < 0.85 * sum(det[:3]), det
    mask = [r["mask"] for r in log if r["rois"] > 0]
    assert len(mask) >= 3 and mask[-1] < 0.5 * mask[0], mask


def test_stage2_adapters_only_moves_only_the_adapters(data_root: Path, tmp_path: Path):
    torch.manual_seed(0)
    sv = tmp_path / "sv"
    train_detection(_config(data_root, steps=2), sv, progress=False)
    cfg = _config(data_root, adapters=True, stage=2, steps=2, init_from=str(sv),
                  adapters_only=True, batch_size=1)  # fmt: skip
    train_detection(cfg, tmp_path / "online", progress=False)
    before = load_file(str(sv / "model.safetensors"))
    after = load_file(str(tmp_path / "online" / "model.safetensors"))
    moved = [k for k in after if k.startswith("detector.adapters.")]
    assert moved and any(not torch.equal(after[k], torch.zeros_like(after[k])) for k in moved)
    for k, v in before.items():
        if "num_batches_tracked" not in k:
            assert torch.equal(v, after[k]), k
    online, _ = load_instance_segmenter(tmp_path / "online")
    inner, _ = load_instance_segmenter(tmp_path / "online", single_view=True)
    assert online.online and not inner.online and not online.training
    sd = inner.state_dict()
    assert all(torch.equal(sd[k], before[k]) for k in before if "num_batches_tracked" not in k)
    # the shipped form: fp16 online checkpoint, and TD3D-SV exported out of it
    from online3d.train.export import export_run

    export_run(tmp_path / "online", tmp_path / "asset")
    export_run(tmp_path / "asset", tmp_path / "sv_copy", single_view=True)
    copy, _ = load_instance_segmenter(tmp_path / "sv_copy")
    assert not copy.online
    assert not any(k.startswith("detector.adapters.") for k in load_file(
        str(tmp_path / "sv_copy" / "model.safetensors")))  # fmt: skip


def test_instance_benchmark_command_on_a_trained_run(data_root: Path, tmp_path: Path):
    torch.manual_seed(0)
    train_detection(_config(data_root, steps=2), tmp_path / "sv", progress=False)
    ns = argparse.Namespace(
        data=str(data_root), method=[f"TD3D-SV:sv={tmp_path / 'sv'}"], points=800,
        max_scenes=1, keyframe_interval=1, out=str(tmp_path / "res" / "inst"), device="cpu",
        threads=1, quiet=True, append=False, columns=["1 seq", "len 5"],
    )  # fmt: skip
    assert run_instance_benchmark_command(ns) == 0
    res_dir = tmp_path / "res"
    assert (res_dir / "inst.png").is_file() and (res_dir / "inst_ap50.png").is_file()
    data = json.loads((tmp_path / "res" / "inst.json").read_text())
    assert data["task"] == "instance" and data["columns"] == ["1 seq", "len 5"]
    res = data["results"]["TD3D-SV"]["1 seq"]
    assert {"AP", "AP@0.5", "AP@0.25", "per_class"} <= set(res)
    assert res["AP@0.25"] is None or 0.0 <= res["AP@0.25"] <= 1.0
    assert data["methods"][0]["provenance"]["runs"]
    with pytest.raises(ValueError, match="point-only"):  # an SV model is no offline row
        run_instance_benchmark([Method("x", str(tmp_path / "sv"), "offline")], data_root,
                               PreprocessConfig(num_points=800))  # fmt: skip


def test_stage0_offline_model_trains_and_scores_as_an_offline_row(data_root: Path, tmp_path):
    cfg = _config(data_root, stage=0, steps=8)
    assert cfg.instance is not None
    point_only = replace(cfg.instance, detector=replace(cfg.instance.detector, image=None))
    cfg = replace(cfg, instance=point_only,
                  data=replace(cfg.data, offline_points=3000, offline_crop=3.0))  # fmt: skip
    torch.manual_seed(0)
    train_detection(cfg, tmp_path / "off", progress=False)
    log = [r for r in _log(tmp_path / "off") if "loss" in r]
    assert len(log) == 8 and all(r["gt_boxes"] > 0 for r in log)
    assert any(r.get("rois", 0) > 0 for r in log)  # the mask stage trains in stage 0 too
    res = run_instance_benchmark([Method("TD3D offline", str(tmp_path / "off"), "offline")],
                                 data_root, PreprocessConfig(num_points=800), max_scenes=1,
                                 progress=False, columns=["1 seq", "len 5"])  # fmt: skip
    assert res["sequences"]["1 seq"] == 1 and res["sequences"]["len 5"] >= 1
    assert set(res["results"]["TD3D offline"]) == {"1 seq", "len 5"}


def test_instance_run_starts_from_a_detector_checkpoint(data_root: Path, tmp_path: Path):
    from online3d.factory.models import build_detector, build_instance_segmenter
    from online3d.train.checkpoint import WEIGHTS_NAME, load_init_weights, save_weights

    cfg = _config(data_root)
    assert cfg.instance is not None
    torch.manual_seed(1)
    det = build_detector(cfg.instance.detector)
    save_weights(det, tmp_path / WEIGHTS_NAME)
    torch.manual_seed(2)
    model = build_instance_segmenter(cfg.instance)
    fresh = {k: v.clone() for k, v in model.state_dict().items()}
    kept = load_init_weights(model, tmp_path)
    sd, dsd = model.state_dict(), det.state_dict()
    assert all(torch.equal(sd["detector." + k], v) for k, v in dsd.items())
    rest = [k for k in sd if not k.startswith("detector.")]
    assert rest and sorted(kept) == sorted(rest)  # the mask stage keeps its initial values
    assert all(torch.equal(sd[k], fresh[k]) for k in rest)
    # an instance checkpoint loads as a whole
    model2 = build_instance_segmenter(cfg.instance)
    save_weights(model, tmp_path / "inst.safetensors")
    assert load_init_weights(model2, tmp_path / "inst.safetensors") == []
