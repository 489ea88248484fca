"""Detector training: box targets under augmentation, stage 1 learns, stage 2 starts from stage 1
with a frozen image model and trained adapters, exact resume, background-only frames."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from online3d.config import (
    DataConfig,
    ExperimentConfig,
    TrainConfig,
    detector_adapter_config,
    detector_small_config,
    replace,
)
from online3d.data.dataset import SceneBoxes, SceneFrames, list_scenes, load_scene_boxes
from online3d.data.preprocess import PreprocessConfig
from online3d.data.synth.generate import SynthConfig, generate_dataset
from online3d.factory.models import build_detector
from online3d.train.augment import random_world_transform
from online3d.train.detection import (
    augment_with_boxes,
    observed_targets,
    train_detection,
    transform_boxes,
)


@pytest.fixture(scope="module")
def data_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("det_train") / "synth"
    generate_dataset(root, 2, 0, SynthConfig(frames=6, width=80, height=60, point_spacing=0.05),
                     progress=False)  # fmt: skip
    return root


def _config(root: Path, **train: object) -> ExperimentConfig:
    det = replace(detector_small_config(width=8, prune_k=500), voxel_size=0.05)
    data = DataConfig(
        train_root=str(root), val_root=str(root), train=PreprocessConfig(num_points=1500),
        test=PreprocessConfig(num_points=1500), min_box_points=30, clip_length=3, clip_gap=1,
    )  # fmt: skip
    base = {
        "stage": 1,
        "steps": 20,
        "batch_size": 4,
        "lr": 1e-2,
        "weight_decay": 1e-4,
        "scheduler": "constant",
        "log_every": 1,
        "checkpoint_every": 1000,
        "num_threads": 1,
    }
    base.update(train)
    return ExperimentConfig(name="det_test", task="detection", detector=det, data=data,
                            train=TrainConfig(**base))  # type: ignore[arg-type]  # fmt: skip


def _losses(run: Path) -> list[float]:
    return [json.loads(line)["loss"] for line in (run / "log.jsonl").read_text().splitlines()]


def test_transform_boxes_matches_moved_corner_hull() -> None:
    rng = np.random.default_rng(3)
    lo = torch.tensor(rng.uniform(-2, 2, (5, 3)), dtype=torch.float32)
    boxes = torch.cat(
        [lo, lo + torch.tensor(rng.uniform(0.1, 1.5, (5, 3)), dtype=torch.float32)], 1
    )
    for k in range(6):
        T = random_world_transform(np.random.default_rng([k]), right_angles=True)
        # brute force: many points in each box, moved; their extremes are the moved box
        u = torch.rand(1000, 3, generator=torch.Generator().manual_seed(k))
        u[:8] = torch.tensor([[i & 1, (i >> 1) & 1, (i >> 2) & 1] for i in range(8)]).float()
        for b, box in enumerate(boxes):
            pts = box[:3] + u * (box[3:] - box[:3])
            moved = pts @ T[:3, :3].t() + T[:3, 3]
            ref = torch.cat([moved.min(0).values, moved.max(0).values])
            torch.testing.assert_close(transform_boxes(boxes, T)[b], ref, atol=1e-5, rtol=0)
            # a right-angle rotation keeps the box's volume (no hull growth)
            vol = (box[3:] - box[:3]).prod()
            out = transform_boxes(box[None], T)[0]
            assert math.isclose(float((out[3:] - out[:3]).prod()), float(vol), rel_tol=1e-5)


def test_observed_targets_hand_case() -> None:
    boxes = SceneBoxes(np.arange(18, dtype=np.float32).reshape(3, 6),
                       np.array([4, 7, 2]), np.array([3, 5, 9]))  # fmt: skip
    inst = torch.tensor([3] * 4 + [5] * 2 + [9] * 6 + [0] * 10 + [8] * 7)
    bx, cl = observed_targets(inst, boxes, min_points=4)
    assert cl.tolist() == [4, 2]  # instance 5 has 2 points; 0 is "none"; 8 has no box
    assert torch.equal(bx, torch.from_numpy(boxes.boxes[[0, 2]]))
    with pytest.raises(ValueError, match="instance"):
        observed_targets(None, boxes, 1, where="scene x frame 3")


def test_augmented_frame_points_stay_in_their_boxes(data_root: Path) -> None:
    scenes = list_scenes(data_root)
    frames = SceneFrames(scenes)
    boxes = load_scene_boxes(scenes[0])
    f = frames.load(frames.refs[2], PreprocessConfig(num_points=1500), np.random.default_rng(0))
    bx, cl = observed_targets(f.instances, boxes, 30)
    assert len(bx) >= 1
    ids = boxes.observed(f.instances.numpy(), 30).instances
    for seed in range(4):
        (g,), ((mb, mc),) = augment_with_boxes([f], [(bx, cl)], np.random.default_rng(seed))
        assert torch.equal(mc, cl)
        assert not torch.allclose(g.points, f.points)
        for box, inst in zip(mb, ids, strict=True):
            p = g.points[f.instances == int(inst)]  # depth noise: up to ~1 mm outside
            assert ((p >= box[:3] - 0.01) & (p <= box[3:] + 0.01)).all()
            assert (p.min(0).values - box[:3]).max() < 0.3  # and they fill it (not a hull)


def test_stage1_learns_and_stage2_starts_from_it(data_root: Path, tmp_path: Path) -> None:
    sv_cfg = _config(data_root)
    train_detection(sv_cfg, tmp_path / "sv", progress=False)
    losses = _losses(tmp_path / "sv")
    assert len(losses) == 20 and all(math.isfinite(x) for x in losses)
    assert np.mean(losses[-3:]) < 0.9 * np.mean(losses[:3]), losses

    det = replace(sv_cfg.detector, adapters=detector_adapter_config(queue_length=4))
    on_cfg = replace(_config(data_root, stage=2, steps=3, batch_size=2, lr=1e-3,
                             init_from=str(tmp_path / "sv")), detector=det)  # fmt: skip
    train_detection(on_cfg, tmp_path / "on", progress=False)
    sv_w = load_file(str(tmp_path / "sv" / "model.safetensors"))
    on_w = load_file(str(tmp_path / "on" / "model.safetensors"))
    assert all(math.isfinite(x) for x in _losses(tmp_path / "on"))
    # image model frozen in stage 2 (weights and BN statistics), the backbone trained
    image_keys = [k for k in sv_w if k.startswith("image_net.")]
    assert image_keys and all(torch.equal(sv_w[k], on_w[k]) for k in image_keys)
    assert any(not torch.equal(sv_w[k], on_w[k]) for k in sv_w if k.startswith("backbone."))
    # adapters: new keys, initialised as a fresh model with the run's seed, then trained
    torch.manual_seed(on_cfg.train.seed)
    fresh = build_detector(det).state_dict()
    adapter_keys = [k for k in on_w if k.startswith("adapters.")]
    assert adapter_keys and not any(k in sv_w for k in adapter_keys)
    changed = [k for k in adapter_keys if not torch.equal(fresh[k], on_w[k])]
    assert changed, "stage 2 did not update any adapter weight"


def test_interrupted_run_resumes_exactly(data_root: Path, tmp_path: Path) -> None:
    cfg = _config(data_root, steps=4, batch_size=2)
    train_detection(cfg, tmp_path / "full", progress=False)
    part = train_detection(cfg, tmp_path / "part", progress=False, stop_after=2)
    assert part["phases"]["main"]["interrupted"]
    assert len(_losses(tmp_path / "part")) == 2
    train_detection(cfg, tmp_path / "part", resume=True, progress=False)
    assert _losses(tmp_path / "part") == _losses(tmp_path / "full")
    a = load_file(str(tmp_path / "full" / "model.safetensors"))
    b = load_file(str(tmp_path / "part" / "model.safetensors"))
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_background_only_frames_train_and_bad_configs_are_refused(
    data_root: Path, tmp_path: Path
) -> None:
    cfg = _config(data_root, steps=2, batch_size=2)
    cfg = replace(cfg, data=replace(cfg.data, min_box_points=10**9))  # no frame observes a box
    train_detection(cfg, tmp_path / "bg", progress=False)
    logs = [json.loads(x) for x in (tmp_path / "bg" / "log.jsonl").read_text().splitlines()]
    assert [e["gt_boxes"] for e in logs] == [0.0, 0.0]
    assert all(math.isfinite(e["loss"]) and e["loss"] > 0 for e in logs)
    with pytest.raises(ValueError, match="point-only"):
        train_detection(_config(data_root, stage=0), tmp_path / "x", progress=False)
    with pytest.raises(ValueError, match="adapters"):
        train_detection(_config(data_root, stage=2), tmp_path / "y", progress=False)
    with pytest.raises(ValueError, match="detection"):
        train_detection(replace(cfg, task="semseg"), tmp_path / "z", progress=False)


@pytest.mark.parametrize("source", ["reconstructed", "mesh"])
def test_stage0_trains_the_point_only_model_on_scene_crops(
    data_root: Path, tmp_path: Path, source: str
) -> None:
    cfg = _config(data_root, stage=0, steps=3, batch_size=2)
    cfg = replace(cfg, detector=replace(cfg.detector, image=None),
                  data=replace(cfg.data, offline_points=3000, offline_crop=3.0,
                                    offline_source=source))  # fmt: skip
    train_detection(cfg, tmp_path / "off", progress=False)
    logs = [json.loads(x) for x in (tmp_path / "off" / "log.jsonl").read_text().splitlines()]
    assert len(logs) == 3 and all(math.isfinite(e["loss"]) for e in logs)
    assert np.mean([e["gt_boxes"] for e in logs]) >= 1  # crops hold whole objects' boxes
    weights = load_file(str(tmp_path / "off" / "model.safetensors"))
    assert not any(k.startswith(("image_net.", "fusion.")) for k in weights)
