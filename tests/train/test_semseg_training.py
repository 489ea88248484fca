"""End-to-end training: the loss falls, resume is exact, stage 2 keeps the image model fixed."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest
import torch
import torch.nn.functional as F
from safetensors.torch import load_file

from online3d.config import (
    AdapterConfig,
    DataConfig,
    ExperimentConfig,
    ImageNetConfig,
    SegmenterConfig,
    TrainConfig,
    save_experiment,
)
from online3d.data.preprocess import PreprocessConfig, collate, preprocess_frame
from online3d.data.synth.generate import SynthConfig, SynthScene, generate_dataset
from online3d.factory.models import build_segmenter
from online3d.factory.runs import load_segmenter
from online3d.models.point.minkunet import MinkUNetConfig
from online3d.train.semseg import train_semseg

W = 8
POINT = MinkUNetConfig(
    in_channels=3, stem_channels=W, encoder_channels=(W, 2 * W, 2 * W, 4 * W),
    encoder_blocks=(1, 1, 1, 1), decoder_channels=(2 * W, 2 * W, W, W),
    decoder_blocks=(1, 1, 1, 1), stem_kernel=3,
)  # fmt: skip
MODEL = SegmenterConfig(voxel_size=0.08, image=ImageNetConfig(18, 8, 16), point=POINT)


@pytest.fixture(scope="module")
def data_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("synth")
    small = SynthConfig(frames=8, width=96, height=72, speed=(0.2, 0.3))
    generate_dataset(root, 2, seed=11, config=small, progress=False)
    return root


def experiment(root, name, **train) -> ExperimentConfig:
    pre = PreprocessConfig(num_points=1500)
    return ExperimentConfig(
        name=name,
        model=MODEL,
        data=DataConfig(
            train_root=str(root), val_root=str(root), train=pre, test=pre, clip_length=3, clip_gap=1
        ),  # fmt: skip
        train=TrainConfig(
            **{
                "steps": 6,
                "batch_size": 2,
                "lr": 2e-3,
                "log_every": 1,
                "checkpoint_every": 1000,
                **train,
            }
        ),  # fmt: skip
    )


def test_fixed_batch_loss_falls_by_30_percent():
    torch.manual_seed(0)
    scene = SynthScene.sample(3, 0, SynthConfig(frames=2, width=96, height=72))
    batch = collate(
        [preprocess_frame(f, PreprocessConfig(num_points=2000)) for f in scene.frames()]
    )
    model = build_segmenter(MODEL)
    opt = torch.optim.AdamW(model.parameters(), lr=3e-3)
    losses = []
    for _ in range(40):
        loss = F.cross_entropy(model(batch).logits, batch.labels, ignore_index=-1)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert losses[-1] < 0.7 * losses[0], losses


def losses_of(run_dir) -> list[tuple[str, int, float]]:
    rows = [json.loads(x) for x in (run_dir / "log.jsonl").read_text().splitlines()]
    return [(r["phase"], r["step"], r["loss"]) for r in rows]


def test_resume_continues_exactly(data_root, tmp_path):
    cfg = experiment(data_root, "resume", image_pretrain_steps=2)
    full = tmp_path / "full"
    train_semseg(cfg, full, progress=False)
    part = tmp_path / "part"
    out = train_semseg(cfg, part, progress=False, stop_after=3)  # killed in the main phase
    assert out["phases"]["main"].get("interrupted")
    train_semseg(cfg, part, resume=True, progress=False)
    assert losses_of(part) == losses_of(full)
    a, b = load_file(str(full / "model.safetensors")), load_file(str(part / "model.safetensors"))
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_stage2_from_stage1_freezes_image_and_trains_adapters(data_root, tmp_path):
    sv = tmp_path / "sv"
    train_semseg(experiment(data_root, "sv", steps=2), sv, progress=False)
    cfg = experiment(data_root, "online", stage=2, steps=3, scheduler="step", init_from=str(sv),
                     snapshot_steps=(2,))  # fmt: skip
    cfg = ExperimentConfig(name=cfg.name, model=SegmenterConfig(
        voxel_size=MODEL.voxel_size, image=MODEL.image, point=POINT,
        adapters=AdapterConfig(max_voxels=5000)), data=cfg.data, train=cfg.train)  # fmt: skip
    online = tmp_path / "online"
    train_semseg(cfg, online, progress=False)
    before, after = (
        load_file(str(sv / "model.safetensors")),
        load_file(str(online / "model.safetensors")),
    )
    image_keys = [k for k in before if k.startswith("image_net.")]
    assert image_keys and all(torch.equal(before[k], after[k]) for k in image_keys)
    point_keys = [k for k in before if k.startswith("point_net.") and k.endswith("weight")]
    assert any(not torch.equal(before[k], after[k]) for k in point_keys)
    adapter_gain = [k for k in after if k.startswith("adapters.") and "merge_bn.weight" in k]
    assert adapter_gain and any(after[k].abs().sum() > 0 for k in adapter_gain)
    assert all(torch.isfinite(torch.tensor(r[2])) for r in losses_of(online))
    # the snapshot after step 2 is a loadable run, one optimiser step behind the final weights
    snap = online / "snapshots" / "step_000002"
    assert sorted(p.name for p in (online / "snapshots").iterdir()) == ["step_000002"]
    model, _ = load_segmenter(snap)
    assert model.online
    kept = load_file(str(snap / "model.safetensors"))
    assert any(not torch.equal(kept[k], after[k]) for k in adapter_gain)
    with pytest.raises(ValueError, match="adapters_only"):
        load_segmenter(online, single_view=True)


def test_stage0_trains_the_point_only_model_on_reconstructed_crops(data_root, tmp_path):
    cfg = experiment(data_root, "off", stage=0, steps=3)
    cfg = ExperimentConfig(
        name=cfg.name, model=SegmenterConfig(voxel_size=MODEL.voxel_size, image=None, point=POINT),
        data=DataConfig(**{**cfg.data.__dict__, "offline_points": 2000, "offline_crop": 3.0}),
        train=cfg.train,
    )  # fmt: skip
    assert cfg.data.offline_source == "reconstructed"
    train_semseg(cfg, tmp_path / "off", progress=False)
    logs = [json.loads(x) for x in (tmp_path / "off" / "log.jsonl").read_text().splitlines()]
    assert len(logs) == 3 and all(torch.isfinite(torch.tensor(e["loss"])) for e in logs)
    weights = load_file(str(tmp_path / "off" / "model.safetensors"))
    assert weights and not any(k.startswith(("image_net.", "fusion")) for k in weights)
    with pytest.raises(ValueError, match="point-only"):
        train_semseg(experiment(data_root, "bad", stage=0, steps=1), tmp_path / "bad",
                     progress=False)  # fmt: skip


def test_stage2_adapters_only_keeps_the_single_view_model_exactly(data_root, tmp_path):
    sv = tmp_path / "sv"
    train_semseg(experiment(data_root, "sv", steps=2), sv, progress=False)
    cfg = experiment(data_root, "online", stage=2, steps=3, scheduler="step", init_from=str(sv),
                     adapters_only=True, adapter_lr_scale=10.0)  # fmt: skip
    cfg = ExperimentConfig(name=cfg.name, model=SegmenterConfig(
        voxel_size=MODEL.voxel_size, image=MODEL.image, point=POINT,
        adapters=AdapterConfig(max_voxels=5000)), data=cfg.data, train=cfg.train)  # fmt: skip
    train_semseg(cfg, tmp_path / "online", progress=False)
    before = load_file(str(sv / "model.safetensors"))
    after = load_file(str(tmp_path / "online" / "model.safetensors"))
    kept = [k for k in before if not k.startswith("aux_head.")]
    assert kept and all(torch.equal(before[k], after[k]) for k in kept)  # BN statistics too
    gains = [k for k in after if k.startswith("adapters.") and "merge_bn.weight" in k]
    assert gains and any(after[k].abs().sum() > 0 for k in gains)
    # the online run holds the single-view model: loading it without adapters gives SV exactly
    inner, inner_cfg = load_segmenter(tmp_path / "online", single_view=True)
    alone = load_segmenter(sv)[0].state_dict()
    assert inner_cfg.model.adapters is None and set(inner.state_dict()) == set(alone)
    assert all(torch.equal(v, alone[k]) for k, v in inner.state_dict().items())
    bad = experiment(data_root, "bad", stage=1, steps=1, adapters_only=True)
    with pytest.raises(ValueError, match="adapters_only"):
        train_semseg(bad, tmp_path / "bad", progress=False)


def test_torchrun_stage2_over_two_processes(data_root, tmp_path):
    sv = tmp_path / "sv"
    train_semseg(experiment(data_root, "sv", steps=2), sv, progress=False)
    cfg = experiment(data_root, "online2", stage=2, steps=3, scheduler="step",
                     init_from=str(sv), snapshot_steps=(2,), num_threads=2)  # fmt: skip
    cfg = ExperimentConfig(name=cfg.name, model=SegmenterConfig(
        voxel_size=MODEL.voxel_size, image=MODEL.image, point=POINT,
        adapters=AdapterConfig(max_voxels=5000)), data=cfg.data, train=cfg.train)  # fmt: skip
    save_experiment(cfg, tmp_path / "online2.json")
    run = tmp_path / "run"
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2",
           "-m", "online3d", "train", str(tmp_path / "online2.json"), "--out", str(run),
           "--quiet"]  # fmt: skip
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=300,
                          env=dict(os.environ, OMP_NUM_THREADS="1"))  # fmt: skip
    assert done.returncode == 0, done.stderr[-3000:]
    steps = [json.loads(x)["step"] for x in (run / "log.jsonl").read_text().splitlines()]
    assert steps == [1, 2, 3]  # rank 0 alone logs
    assert (run / "snapshots" / "step_000002" / "model.safetensors").is_file()
    w = load_file(str(run / "model.safetensors"))
    gains = [k for k in w if k.startswith("adapters.") and "merge_bn.weight" in k]
    assert gains and any(w[k].abs().sum() > 0 for k in gains)
    assert all(torch.isfinite(v).all() for v in w.values())
