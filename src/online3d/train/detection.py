"""Training the 3D detector: stage 0 (offline, reconstructed scenes), 1 (single frames, FCAF3D-SV)
and 2 (clips with memory-based adapters); and, with task "instance", the detection-based
instance model (TD3D: offline in stage 0, TD3D-SV in 1, online in 2) on the same data, targets
and steps, its loss adding the mask stage (each sample's targets then carry the GT boxes'
instance ids).

The shape follows :mod:`online3d.train.semseg`:

- stage 0: the point-only detector (``detector.image`` null) on square crops of the
  reconstructed scene point clouds (``offline_training_scenes``); targets are the full boxes of
  the instances with at least ``data.min_box_points`` points in the crop;
- stage 1: random single keyframes, ``train.batch_size`` per step; a frame's targets are the
  full (amodal) scene boxes of the objects it observes (>= ``min_box_points`` sampled points);
- stage 2: clips of ``clip_length`` keyframes ``clip_gap`` apart, one memory (StreamState) per
  batch reset per clip, the loss averaged over the clip with gradients through the memory,
  the image model frozen, adapters initialised from the stage-1 checkpoint (``init_from``).

Augmentation is a rotation about world z by a multiple of 90 degrees plus an x / y shift (so
axis-aligned boxes stay axis-aligned), the same for every frame of a clip and applied to its
boxes too. Everything random derives from ``(seed, stage, step)``, so a resumed run draws the
same data as an uninterrupted one. Frames that observe no box still train (background only).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch

from online3d.config import ExperimentConfig
from online3d.data.dataset import (
    ClipIndex,
    SceneBoxes,
    SceneFrames,
    list_scenes,
    load_scene_boxes,
)
from online3d.data.preprocess import Batch, FrameInput, collate
from online3d.data.reconstruct import offline_training_scenes
from online3d.factory.models import build_detector, build_instance_segmenter
from online3d.models.perception.detector import Detector
from online3d.models.perception.instance import InstanceSegmenter
from online3d.train.augment import (
    random_world_transform,
    scene_crop,
    transform_frames,
)
from online3d.train.checkpoint import WEIGHTS_NAME, load_init_weights, load_weights
from online3d.train.distributed import prepare_model, setup_training
from online3d.train.freeze import freeze_for_training
from online3d.train.loader import StepPlan
from online3d.train.loop import param_groups, run_loop

Targets = tuple[torch.Tensor, torch.Tensor]


def transform_boxes(boxes: torch.Tensor, T: torch.Tensor) -> torch.Tensor:
    """Axis-aligned boxes moved by the world transform ``T``.

    Args:
        boxes: (M, 6) float ``(xmin, ymin, zmin, xmax, ymax, zmax)``, world metres.
        T: (4, 4) rigid transform; exact for rotations about z by multiples of 90 degrees
            (any other rotation gives the axis-aligned hull of the moved box).

    Returns:
        (M, 6) float32 boxes: min / max of the 8 moved corners.
    """
    boxes = boxes.to(torch.float32).reshape(-1, 6)
    if len(boxes) == 0:
        return boxes.clone()
    lo, hi = boxes[:, :3], boxes[:, 3:]
    bits = torch.tensor(
        [[(k >> 0) & 1, (k >> 1) & 1, (k >> 2) & 1] for k in range(8)], dtype=torch.bool
    )
    corners = torch.where(bits[None], hi[:, None, :], lo[:, None, :])  # (M, 8, 3)
    moved = corners @ T[:3, :3].t().to(torch.float32) + T[:3, 3].to(torch.float32)
    return torch.cat([moved.min(1).values, moved.max(1).values], dim=1)


def observed_targets(
    instances: torch.Tensor | None,
    boxes: SceneBoxes,
    min_points: int,
    T: torch.Tensor | None = None,
    where: str = "frame",
) -> Targets:
    """Training targets of one sample: the full scene boxes of the objects it observes.

    Args:
        instances: (N,) int64 instance id of each sampled point (0 = none).
        boxes: the scene's GT boxes keyed by instance.
        min_points: an object is observed with at least this many sampled points.
        T: optional (4, 4) augmentation applied to the sample (moves the boxes too).
        where: names the sample in errors.

    Returns:
        boxes (M, 6) float32 world metres and classes (M,) int64 SCANNET18 indices.
    """
    if instances is None:
        raise ValueError(
            f"{where}: no instance ids; detection training needs instance-filt/ frames "
            "(or instance labels in the scene point cloud)"
        )
    seen = boxes.observed(instances.cpu().numpy(), min_points)
    bx = torch.from_numpy(seen.boxes.astype(np.float32)).reshape(-1, 6)
    if T is not None:
        bx = transform_boxes(bx, T)
    return bx, torch.from_numpy(seen.classes.astype(np.int64))


def augment_with_boxes(
    samples: list[FrameInput], targets: list[Any], rng: np.random.Generator
) -> tuple[list[FrameInput], list[Any]]:
    """One random right-angle world transform for all ``samples`` (a clip) and their boxes
    (the first element of each target tuple; the rest is kept)."""
    T = random_world_transform(rng, right_angles=True)
    moved = [(transform_boxes(t[0], T), *t[1:]) for t in targets]
    return transform_frames(samples, T), moved


def box_instances(
    instances: torch.Tensor | None, boxes: SceneBoxes, min_points: int
) -> torch.Tensor:
    """(M,) int64 instance ids of the boxes :func:`observed_targets` returns (same order)."""
    assert instances is not None
    return torch.from_numpy(boxes.observed(instances.cpu().numpy(), min_points).instances)


def _detection_loss(
    model: Detector | InstanceSegmenter,
    batch: Batch,
    targets: list[Any],
    state: Any = None,
) -> dict[str, torch.Tensor]:
    out = model(batch, state)
    boxes, classes = [t[0] for t in targets], [t[1] for t in targets]
    if isinstance(model, InstanceSegmenter):
        assert batch.instances is not None
        return model.loss(out, boxes, classes, [t[2] for t in targets], batch.instances, state)
    return model.loss(out, boxes, classes)


def _logs(parts: dict[str, torch.Tensor], targets: list[Any]) -> dict[str, float]:
    logs = {k: float(v.item()) for k, v in parts.items() if k != "total"}
    logs["gt_boxes"] = float(np.mean([len(t[0]) for t in targets])) if targets else 0.0
    return logs


def _check_config(config: ExperimentConfig) -> None:
    tc = config.train
    if config.task == "instance":
        if config.instance is None:
            raise ValueError(f"{config.name}: task 'instance' needs an 'instance' section")
        det = config.instance.detector
    else:
        det = config.detector
        if config.task != "detection" or det is None:
            raise ValueError(
                f"{config.name}: train_detection needs task 'detection' and a 'detector' "
                f"section (got task {config.task!r}, detector {'set' if det else 'null'})"
            )
    if tc.stage not in (0, 1, 2):
        raise ValueError(f"{config.name}: train.stage must be 0, 1 or 2, got {tc.stage}")
    if tc.stage == 0 and det.image is not None:
        raise ValueError(
            f"{config.name}: the offline detector (stage 0) is point-only: set detector.image "
            "to null"
        )
    if tc.stage == 2 and det.adapters is None:
        raise ValueError(f"{config.name}: stage 2 needs detector.adapters in the config")
    if tc.image_pretrain_steps:
        raise ValueError(
            f"{config.name}: train.image_pretrain_steps is for semseg (2D labels); the detector's "
            "image model trains with the detector in stage 1, so set it to 0"
        )


def train_detection(
    config: ExperimentConfig,
    run_dir: str | Path,
    resume: bool = False,
    progress: bool = True,
    stop_after: int | None = None,
) -> dict[str, Any]:
    """Train a detector as ``config`` says; write checkpoints into ``run_dir``.

    Args:
        config: a task "detection" experiment (``config.detector`` set).
        run_dir: the run folder (config.json, model.safetensors, train_state.pt, log.jsonl).
        resume: continue from the run folder's weights and train state.
        progress: show a progress bar.
        stop_after: stop with a checkpoint after this many steps (tests of exact resume).

    Returns:
        ``{"phases": {"main": run_loop summary}}``.
    """
    _check_config(config)
    tc, dc = config.train, config.data
    ctx = setup_training(config)
    torch.manual_seed(tc.seed)
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    scenes = list_scenes(dc.train_root, dc.max_scenes)
    model: Detector | InstanceSegmenter
    if config.instance is not None and config.task == "instance":
        model = build_instance_segmenter(config.instance)
        image_net = model.detector.image_net
    else:
        assert config.detector is not None
        model = build_detector(config.detector)
        image_net = model.image_net
    if tc.init_from:
        load_init_weights(model, tc.init_from)
    if resume and (run_dir / WEIGHTS_NAME).is_file():
        load_weights(model, run_dir / WEIGHTS_NAME)
    model = prepare_model(model, config)  # type: ignore[assignment]
    accum = tc.grad_accum

    frozen_image = tc.freeze_image and (tc.stage == 2 or tc.init_from is not None)
    keep_frozen_eval = freeze_for_training(model, tc, [image_net], frozen_image)
    params = param_groups(model, tc)
    with_ids = config.task == "instance"

    if tc.stage == 0:
        gts = offline_training_scenes(
            scenes, dc.offline_source, dc.test, dc.offline_voxel, dc.keyframe_interval,
            dc.label_map, progress, start=ctx.rank * len(scenes) // ctx.world,
        )  # fmt: skip
        gt_boxes = [
            SceneBoxes(g.boxes.astype(np.float32), g.box_classes.astype(np.int64),
                       g.box_instances.astype(np.int64))
            for g in gts
        ]  # fmt: skip

        def stage0_load(step: int, micro: int) -> tuple[Batch, list[Any]]:
            items = ctx.step_items(tc.seed, 4, step, len(gts), tc.batch_size, micro, accum)
            picks = [i for i, _ in items]
            rngs = [rng for _, rng in items]
            samples = [scene_crop(gts[i], dc.offline_crop, dc.offline_points, rng)
                       for i, rng in items]  # fmt: skip
            targets = [
                observed_targets(s.instances, gt_boxes[i], dc.min_box_points,
                                 where=f"scene {scenes[i].name}")
                for s, i in zip(samples, picks, strict=True)
            ]  # fmt: skip
            if with_ids:
                targets = [
                    (*t, box_instances(s.instances, gt_boxes[i], dc.min_box_points))
                    for t, s, i in zip(targets, samples, picks, strict=True)
                ]
            moved = [
                augment_with_boxes([s], [t], rng)
                for s, t, rng in zip(samples, targets, rngs, strict=True)
            ]
            return collate([m[0][0] for m in moved]), [m[1][0] for m in moved]

        return _run(model, config, run_dir, StepPlan(stage0_load, detection_step(model)),
                    params, resume, progress, stop_after)  # fmt: skip

    frames = SceneFrames(scenes, dc.keyframe_interval, dc.label_map)
    boxes = [load_scene_boxes(s, dc.label_map) for s in scenes]

    def load(ref: Any, rng: np.random.Generator) -> tuple[FrameInput, Any]:
        f = frames.load(ref, dc.train, rng)
        where = f"{scenes[ref.scene].name} keyframe {ref.position}"
        t = observed_targets(f.instances, boxes[ref.scene], dc.min_box_points, where=where)
        if with_ids:
            return f, (*t, box_instances(f.instances, boxes[ref.scene], dc.min_box_points))
        return f, t

    if tc.stage == 1:

        def stage1_load(step: int, micro: int) -> tuple[Batch, list[Any]]:
            samples, targets = [], []
            for i, rng in ctx.step_items(tc.seed, 2, step, len(frames), tc.batch_size, micro,
                                         accum):  # fmt: skip
                f, t = load(frames.refs[i], rng)
                (f,), (t,) = augment_with_boxes([f], [t], rng)
                samples.append(f)
                targets.append(t)
            return collate(samples), targets

        plan = StepPlan(stage1_load, detection_step(model, keep_frozen_eval))

    else:
        clips = ClipIndex(frames, dc.clip_length, dc.clip_gap)

        def stage2_load(step: int, micro: int) -> list[tuple[Batch, list[Any]]]:
            per_clip = []
            for i, rng in ctx.step_clips(tc.seed, step, len(clips), tc.batch_size, micro,
                                         accum):  # fmt: skip
                loaded = [load(r, rng) for r in clips.refs(i)]
                per_clip.append(augment_with_boxes([x[0] for x in loaded],
                                                   [x[1] for x in loaded], rng))  # fmt: skip
            return [
                (collate([clip[0][t] for clip in per_clip]), [clip[1][t] for clip in per_clip])
                for t in range(dc.clip_length)
            ]

        def stage2_loss(
            frames_t: list[tuple[Batch, list[Any]]],
        ) -> tuple[torch.Tensor, dict[str, float]]:
            keep_frozen_eval()
            # the instance model's mask stage reads the clip's memory (its training state)
            state = (model.new_state(training=True) if isinstance(model, InstanceSegmenter)
                     else model.new_state())  # fmt: skip
            total = torch.zeros((), device=ctx.device)
            sums: dict[str, float] = {}
            for batch, targets in frames_t:
                parts = _detection_loss(model, batch, targets, state)
                total = total + parts["total"]
                for k, v in _logs(parts, targets).items():
                    sums[k] = sums.get(k, 0.0) + v / len(frames_t)
            return total / len(frames_t), sums

        plan = StepPlan(stage2_load, stage2_loss)

    return _run(model, config, run_dir, plan, params, resume, progress, stop_after)


def detection_step(model: Detector | InstanceSegmenter, before: Any = None) -> Any:
    """The loss of one collated batch and its targets (stages 0 and 1); ``before()`` runs
    first (keeps the frozen modules in eval mode)."""

    def step(data: tuple[Batch, list[Any]]) -> tuple[torch.Tensor, dict[str, float]]:
        if before is not None:
            before()
        batch, targets = data
        parts = _detection_loss(model, batch, targets)
        return parts["total"], _logs(parts, targets)

    return step


def _run(
    model: Detector | InstanceSegmenter,
    config: ExperimentConfig,
    run_dir: Path,
    plan: StepPlan,
    params: list[torch.nn.Parameter],
    resume: bool,
    progress: bool,
    stop_after: int | None,
) -> dict[str, Any]:
    summary: dict[str, Any] = {"phases": {}}
    summary["phases"]["main"] = run_loop(
        model, config, run_dir, plan, params, 0, config.train.steps,
        resume=resume, progress=progress, phase="main", stop_after=stop_after,
    )  # fmt: skip
    return summary
