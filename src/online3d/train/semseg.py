"""Training the semantic segmenter: stage 1 (single frames, MkNet-SV) and stage 2 (clips).

Stage 1 (paper): optionally pre-train the image model on the task (a 2D classifier on the
image features, supervised at the sampled points' pixels), then train M_SV with the image
model fixed. Stage 2: insert adapters, initialise from the stage-1 checkpoint, fine-tune on
clips of ``clip_length`` keyframes with the memory reset per clip, the image backbone frozen and
gradients flowing through the memory.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from online3d.config import ExperimentConfig
from online3d.data.classes import SCANNET20
from online3d.data.dataset import ClipIndex, SceneFrames, list_scenes
from online3d.data.preprocess import Batch, FrameInput, collate
from online3d.data.reconstruct import offline_training_scenes
from online3d.factory.models import build_segmenter
from online3d.fileio import atomic_write_json
from online3d.geometry.camera import project_to_pixels
from online3d.models.perception.segmenter import SemanticSegmenter
from online3d.models.point.fusion import sample_image_features
from online3d.train.augment import augment, scene_crop
from online3d.train.checkpoint import ADAPTER_PREFIX, WEIGHTS_NAME, load_weights
from online3d.train.distributed import prepare_model, setup_training
from online3d.train.freeze import freeze_for_training
from online3d.train.loader import StepPlan
from online3d.train.loop import param_groups, run_loop


def class_weights(frames: SceneFrames, num_classes: int, max_frames: int = 300) -> torch.Tensor:
    """Inverse-log-frequency class weights from the 2D labels of up to ``max_frames`` frames.

    ``w_c = 1 / log(1.2 + p_c)`` (ENet), normalised to mean 1 over the classes present;
    absent classes get weight 1.
    """
    counts = np.zeros(num_classes, dtype=np.float64)
    picks = np.linspace(0, len(frames) - 1, min(max_frames, len(frames))).astype(int)
    for i in picks:
        ref = frames.refs[i]
        f = frames.readers[ref.scene].frame(ref.position)
        if f.semantic is None:
            continue
        lab = f.semantic[f.semantic >= 0]
        counts += np.bincount(lab, minlength=num_classes)[:num_classes]
    if counts.sum() == 0:
        return torch.ones(num_classes)
    p = counts / counts.sum()
    w = 1.0 / np.log(1.2 + p)
    present = counts > 0
    w = w / w[present].mean()
    w[~present] = 1.0
    return torch.tensor(w, dtype=torch.float32)


def point_aux_loss(
    model: SemanticSegmenter, batch: Batch, aux_logits: torch.Tensor, weights: torch.Tensor | None
) -> torch.Tensor:
    """2D auxiliary loss: image logits sampled at each point's pixel vs the point label."""
    assert model.image_net is not None and batch.labels is not None
    uvz = project_to_pixels(batch.points, batch.K[batch.batch], batch.T_wc[batch.batch])
    logits = sample_image_features(aux_logits, uvz[:, :2], batch.batch, model.image_net.out_stride)
    return F.cross_entropy(logits, batch.labels, weight=weights, ignore_index=-1)


def _require_labels(batch: Batch) -> torch.Tensor:
    if batch.labels is None:
        raise ValueError("training frames have no semantic labels (label-filt missing?)")
    return batch.labels


def train_semseg(
    config: ExperimentConfig,
    run_dir: str | Path,
    resume: bool = False,
    progress: bool = True,
    stop_after: int | None = None,
) -> dict[str, Any]:
    """Train a semantic segmenter as ``config`` says; write checkpoints into ``run_dir``."""
    tc, dc = config.train, config.data
    ctx = setup_training(config)
    torch.manual_seed(tc.seed)
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    frames_scenes = list_scenes(dc.train_root, dc.max_scenes)
    frames = SceneFrames(frames_scenes, dc.keyframe_interval, dc.label_map)
    pretrain = tc.stage == 1 and tc.image_pretrain_steps > 0
    model = build_segmenter(config.model, aux_head=pretrain or tc.aux_2d_weight > 0)
    if tc.init_from:
        load_weights(model, Path(tc.init_from) / "model.safetensors"
                     if Path(tc.init_from).is_dir() else tc.init_from,
                     allow_missing_prefix=ADAPTER_PREFIX)  # fmt: skip
    if resume and (run_dir / WEIGHTS_NAME).is_file():
        load_weights(model, run_dir / WEIGHTS_NAME)
    if tc.stage == 0 and config.model.image is not None:
        raise ValueError(
            f"{config.name}: the offline model (stage 0) is point-only: model.image null"
        )
    if tc.stage == 2 and model.adapters is None:
        raise ValueError(f"{config.name}: stage 2 needs model.adapters in the config")
    model = prepare_model(model, config)

    weights_path = run_dir / "class_weights.json"
    if weights_path.exists():
        weights = torch.tensor(json.loads(weights_path.read_text())["weights"])
    else:
        weights = class_weights(frames, config.model.num_classes)
        if ctx.is_main:
            atomic_write_json(
                weights_path, {"classes": list(SCANNET20), "weights": weights.tolist()},
                indent=None,
            )  # fmt: skip
    if not tc.class_weights:
        weights = torch.ones_like(weights)
    weights = weights.to(ctx.device)
    accum = tc.grad_accum

    def load_frames(refs: list, rng: np.random.Generator) -> list[FrameInput]:
        return [frames.load(r, dc.train, rng) for r in refs]

    summary: dict[str, Any] = {"phases": {}}
    if pretrain:
        assert model.aux_head is not None and model.image_net is not None
        image_params = list(model.image_net.parameters()) + list(model.aux_head.parameters())

        def image_load(step: int, micro: int) -> Batch:
            items = ctx.step_items(tc.seed, 1, step, len(frames), tc.batch_size, micro, accum)
            return collate([augment(load_frames([frames.refs[i]], rng), rng)[0]
                            for i, rng in items])  # fmt: skip

        def image_loss(batch: Batch) -> tuple[torch.Tensor, dict[str, float]]:
            assert model.aux_head is not None
            img, _ = model.image_features(batch, None)
            return point_aux_loss(model, batch, model.aux_head(img), weights), {}

        summary["phases"]["image"] = run_loop(
            model, config, run_dir, StepPlan(image_load, image_loss), image_params, 0,
            tc.image_pretrain_steps,
            resume=resume, progress=progress, phase="image", stop_after=stop_after,
        )  # fmt: skip
        if summary["phases"]["image"].get("interrupted"):
            return summary
        resume = True  # the main phase continues from the pre-trained weights just saved

    frozen_image = tc.freeze_image and (pretrain or tc.stage == 2 or tc.init_from is not None)
    keep_frozen_eval = freeze_for_training(
        model, tc, [model.image_net, model.aux_head], frozen_image
    )
    params = param_groups(model, tc)
    aux_w = tc.aux_2d_weight if (model.aux_head is not None and not frozen_image) else 0.0

    if tc.stage == 0:
        scene_sets = offline_training_scenes(
            frames_scenes, dc.offline_source, dc.test, dc.offline_voxel, dc.keyframe_interval,
            dc.label_map, progress, start=ctx.rank * len(frames_scenes) // ctx.world,
        )  # fmt: skip

        def main_load(step: int, micro: int) -> Any:
            items = ctx.step_items(tc.seed, 4, step, len(scene_sets), tc.batch_size, micro,
                                   accum)  # fmt: skip
            return collate([
                augment([scene_crop(scene_sets[i], dc.offline_crop, dc.offline_points, rng)],
                        rng)[0]
                for i, rng in items
            ])  # fmt: skip

        def main_loss(batch: Any) -> tuple[torch.Tensor, dict[str, float]]:
            out = model(batch)
            loss = F.cross_entropy(out.logits, _require_labels(batch), weight=weights,
                                   ignore_index=-1)  # fmt: skip
            return loss, {"ce": float(loss.item())}

    elif tc.stage == 1:

        def main_load(step: int, micro: int) -> Any:
            items = ctx.step_items(tc.seed, 2, step, len(frames), tc.batch_size, micro, accum)
            return collate([augment(load_frames([frames.refs[i]], rng), rng)[0]
                            for i, rng in items])  # fmt: skip

        def main_loss(batch: Any) -> tuple[torch.Tensor, dict[str, float]]:
            keep_frozen_eval()
            out = model(batch)
            loss = F.cross_entropy(out.logits, _require_labels(batch), weight=weights,
                                   ignore_index=-1)  # fmt: skip
            logs = {"ce": float(loss.item())}
            if aux_w > 0 and out.aux_logits is not None:
                aux = point_aux_loss(model, batch, out.aux_logits, weights)
                loss = loss + aux_w * aux
                logs["aux"] = float(aux.item())
            return loss, logs

    else:
        clips = ClipIndex(frames, dc.clip_length, dc.clip_gap)

        def main_load(step: int, micro: int) -> Any:
            per_clip = [
                augment(load_frames(clips.refs(i), rng), rng)
                for i, rng in ctx.step_clips(
                    tc.seed, step, len(clips), tc.batch_size, micro, accum
                )  # fmt: skip
            ]
            return [collate([clip[t] for clip in per_clip]) for t in range(dc.clip_length)]

        def main_loss(batches: Any) -> tuple[torch.Tensor, dict[str, float]]:
            keep_frozen_eval()
            state = model.new_state()
            total = torch.zeros((), device=ctx.device)
            for batch in batches:
                out = model(batch, state)
                total = total + F.cross_entropy(
                    out.logits, _require_labels(batch), weight=weights, ignore_index=-1
                )
            loss = total / dc.clip_length
            return loss, {"ce": float(loss.item())}

    first = tc.image_pretrain_steps if pretrain else 0
    summary["phases"]["main"] = run_loop(
        model, config, run_dir, StepPlan(main_load, main_loss), params, first, first + tc.steps,
        resume=resume, progress=progress, phase="main", stop_after=stop_after,
    )  # fmt: skip
    return summary
