"""Experiment configs load from JSON strictly; checkpoints are atomic and load after moves."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
import torch

from online3d.config import ConfigError, ExperimentConfig, from_dict, load_experiment, to_dict
from online3d.factory.models import build_segmenter
from online3d.train.checkpoint import (
    CheckpointError,
    atomic_write,
    load_config,
    load_weights,
    resolve_run,
    save_run,
)

CONFIGS = sorted((Path(__file__).resolve().parents[2] / "configs").glob("*.json"))


@pytest.mark.parametrize("path", CONFIGS, ids=lambda p: p.stem)
def test_shipped_configs_round_trip(path):
    cfg = load_experiment(path)
    assert cfg.name == path.stem
    assert from_dict(ExperimentConfig, json.loads(json.dumps(to_dict(cfg)))) == cfg
    # the kind of model a config trains follows its name: offline = stage 0 point-only,
    # online = stage 2 with adapters, sv = stage 1
    if cfg.task == "instance":
        assert cfg.instance is not None
        net = cfg.instance.detector
    else:
        net = cfg.model if cfg.task == "semseg" else cfg.detector
    stage = {"offline": 0, "sv": 1}.get(path.stem.split("_")[2], 2)
    assert cfg.train.stage == stage
    assert (net.image is None) == (stage == 0)
    assert (net.adapters is not None) == (stage == 2)


def test_config_errors_name_the_key():
    data = to_dict(ExperimentConfig())
    data["train"]["stepz"] = 3
    with pytest.raises(ConfigError, match=r"train: unknown key\(s\) \['stepz'\]"):
        from_dict(ExperimentConfig, data)
    data = to_dict(ExperimentConfig())
    data["model"]["voxel_size"] = "big"
    with pytest.raises(ConfigError, match="model.voxel_size: expected a number"):
        from_dict(ExperimentConfig, data)


def test_atomic_write_keeps_old_file_on_failure(tmp_path):
    p = tmp_path / "x.bin"
    atomic_write(p, lambda f: f.write(b"old"))

    def boom(f):
        f.write(b"partial")
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        atomic_write(p, boom)
    assert p.read_bytes() == b"old"
    assert [q.name for q in tmp_path.iterdir()] == ["x.bin"]


def test_sv_checkpoint_loads_into_online_model_after_move(tmp_path):
    cfg = load_experiment(CONFIGS[0].parent / "semseg_synth_sv.json")
    sv = build_segmenter(cfg.model)
    save_run(tmp_path / "run", sv, cfg)
    moved = tmp_path / "elsewhere" / "run"
    shutil.move(str(tmp_path / "run"), moved)
    assert resolve_run(moved / "model.safetensors") == moved
    assert load_config(moved) == cfg
    online_cfg = load_experiment(CONFIGS[0].parent / "semseg_synth_online.json")
    online = build_segmenter(online_cfg.model)
    missing = load_weights(online, moved / "model.safetensors", allow_missing_prefix="adapters.")
    assert missing and all(k.startswith("adapters.") for k in missing)
    for k, v in sv.state_dict().items():
        assert torch.equal(online.state_dict()[k], v)
    with pytest.raises(CheckpointError, match="missing"):
        load_weights(online, moved / "model.safetensors")
    with pytest.raises(CheckpointError, match="not a run folder .*shipped model"):
        resolve_run(tmp_path)
    with pytest.raises(CheckpointError, match="no such file or folder"):
        resolve_run(tmp_path / "gone")
    assert resolve_run("semantic").name == "semseg_synth_online_adapters_sv120ft"  # a shipped name


def test_export_halves_weights_and_keeps_outputs(tmp_path):
    from online3d.data.preprocess import PreprocessConfig, collate, preprocess_frame
    from online3d.data.synth.generate import SynthConfig, SynthScene
    from online3d.factory.runs import load_segmenter
    from online3d.train.export import export_run

    cfg = load_experiment(CONFIGS[0].parent / "semseg_synth_sv.json")
    torch.manual_seed(0)
    model = build_segmenter(cfg.model, aux_head=True).eval()
    save_run(tmp_path / "run", model, cfg)
    export_run(tmp_path / "run", tmp_path / "small")
    full = (tmp_path / "run" / "model.safetensors").stat().st_size
    half = (tmp_path / "small" / "model.safetensors").stat().st_size
    assert half < 0.55 * full
    small, _ = load_segmenter(tmp_path / "small")
    frame = next(SynthScene.sample(1, 0, SynthConfig(frames=1, width=96, height=72)).frames())
    batch = collate([preprocess_frame(frame, PreprocessConfig(num_points=2000))])
    ref, _ = load_segmenter(tmp_path / "run")
    with torch.no_grad():
        a, b = ref(batch).logits.softmax(1), small(batch).logits.softmax(1)
    assert (a - b).abs().max() < 2e-2
    assert (a.argmax(1) == b.argmax(1)).float().mean() > 0.97


def test_export_single_view_drops_adapters_and_refuses_other_online_runs(tmp_path):
    from online3d.train.export import export_run

    cfg = load_experiment(CONFIGS[0].parent / "semseg_synth_online_adapters.json")
    torch.manual_seed(0)
    online = build_segmenter(cfg.model).eval()
    with torch.no_grad():  # trained-looking adapters: the export must not carry them
        for name, p in online.named_parameters():
            if name.startswith("adapters."):
                p.normal_()
    save_run(tmp_path / "run", online, cfg)
    export_run(tmp_path / "run", tmp_path / "sv", half=False, single_view=True)
    sv_cfg = load_config(tmp_path / "sv")
    assert sv_cfg.model.adapters is None and sv_cfg.model.point == cfg.model.point
    sv = build_segmenter(sv_cfg.model)
    assert load_weights(sv, tmp_path / "sv" / "model.safetensors") == []
    ref = {k: v for k, v in online.state_dict().items() if not k.startswith("adapters.")}
    assert sv.state_dict().keys() == ref.keys()
    assert all(torch.equal(sv.state_dict()[k], v) for k, v in ref.items())
    # usable as train.init_from of a new stage 2: the adapters start from zero-init again
    fresh = build_segmenter(cfg.model)
    missing = load_weights(
        fresh, tmp_path / "sv" / "model.safetensors", allow_missing_prefix="adapters."
    )
    assert missing and all(k.startswith("adapters.") for k in missing)

    recipe2 = load_experiment(CONFIGS[0].parent / "semseg_synth_online.json")
    save_run(tmp_path / "r2", build_segmenter(recipe2.model), recipe2)
    with pytest.raises(ValueError, match="adapters_only"):
        export_run(tmp_path / "r2", tmp_path / "r2_sv", single_view=True)
    assert not (tmp_path / "r2_sv").exists()
    with pytest.raises(ValueError, match="run folder itself"):
        export_run(tmp_path / "run", tmp_path / "run")
