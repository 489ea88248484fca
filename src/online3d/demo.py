"""``online3d demo`` and ``online3d run``: stream a scene through the online perceiver.

The demo generates a fresh SynthRooms scene (a seed no training scene uses), streams it frame
by frame through the shipped online segmenter and the single-view model, prints per-frame
progress and latency, reports the final mIoU of both on the observed points, writes a PNG of the
labelled scene beside the ground truth and a rerun recording (``.rrd``) of the stream. With an
instance model (the shipped one when present, or ``--instances``) it also streams TD3D-SV and
its online version, scores their instances (AP on the fused points) and draws them coloured
by instance beside the ground-truth instances.
``online3d run`` does the same on any sequence a reader knows (ScanNet export, ``.sens``,
7-Scenes, TUM), with ground truth only where the data has labels.
"""

from __future__ import annotations

import time
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from online3d.data.classes import SCANNET18, SCANNET20, SEMANTIC_TO_OBJECT, colorize_instances
from online3d.data.dataset import SceneBoxes
from online3d.data.frame import Frame
from online3d.data.preprocess import preprocess_frame
from online3d.eval.detection import DetectionEvaluator
from online3d.eval.detection_eval import sequence_boxes
from online3d.eval.instance import InstanceEvaluator
from online3d.eval.provenance import provenance
from online3d.eval.semseg import ConfusionMatrix
from online3d.eval.sequences import voxel_ground_truth
from online3d.factory.perceivers import check_run
from online3d.fileio import atomic_write_json
from online3d.models.perception.instance import voxel_instances
from online3d.perceiver import OnlinePerceiver
from online3d.shipped import shipped_path
from online3d.shipped_info import saved_benchmark
from online3d.sparse import coords_to_keys

ONLINE_CHECKPOINT = shipped_path("semantic")
DET_ONLINE_CHECKPOINT = shipped_path("detection")
INST_ONLINE_CHECKPOINT = shipped_path("instance")
DEMO_SEED = 90210
"""Seed of the demo scene: no training or validation scene uses it."""
DEMO_SPEED = (0.05, 0.2)
"""Camera metres per frame of the demo stream: keyframe spacing, as the training data."""


def _on_fused(fused_keys: torch.Tensor, keys: torch.Tensor, values: torch.Tensor,
              fill: int) -> torch.Tensor:  # fmt: skip
    """``values`` of the sorted voxel ``keys`` looked up at the fused voxels (``fill`` where a
    fused voxel has no entry)."""
    if len(keys) == 0:
        return torch.full_like(fused_keys, fill)
    pos = torch.searchsorted(keys, fused_keys).clamp(max=len(keys) - 1)
    return torch.where(keys[pos] == fused_keys, values[pos], torch.full_like(pos, fill))


def _semantic_truth(perceiver: OnlinePerceiver, inputs: list) -> torch.Tensor:
    if any(x.labels is None for x in inputs):
        raise ValueError("frames without semantic labels have no ground truth")
    pts = torch.cat([x.points for x in inputs])
    labs = torch.cat([x.labels for x in inputs])
    keys, gt = voxel_ground_truth(pts, labs, perceiver.fusion.voxel_size, len(SCANNET20))
    return _on_fused(perceiver.fusion.keys, keys, gt, -1)


def observed_ground_truth(
    perceiver: OnlinePerceiver, frames: list[Frame]
) -> tuple[np.ndarray, np.ndarray]:
    """GT label of every fused voxel of ``perceiver`` (-1 unknown) from the frames' labels.

    Uses the same sampled points the perceiver saw (the one preprocessing path is
    deterministic for a given frame).
    """
    inputs = [preprocess_frame(f, perceiver.preprocess) for f in frames]
    return _semantic_truth(perceiver, inputs).numpy(), perceiver.fusion.points().numpy()


def observed_instance_truth(
    perceiver: OnlinePerceiver, frames: list[Frame]
) -> tuple[np.ndarray, np.ndarray]:
    """GT instance of every fused voxel of ``perceiver`` (the most frequent id of its sampled
    points, 0 = none) and its SCANNET18 class (-1 for void and non-object classes), from the
    frames' instance and semantic labels."""
    inputs = [preprocess_frame(f, perceiver.preprocess) for f in frames]
    if any(x.instances is None or x.labels is None for x in inputs):
        raise ValueError("frames without instance or semantic labels have no instance truth")
    pts = torch.cat([x.points for x in inputs])
    inst = torch.cat([x.instances for x in inputs])  # type: ignore[misc]
    keys = coords_to_keys(torch.floor(pts / perceiver.fusion.voxel_size).to(torch.int64))
    uk, inv = torch.unique(keys, return_inverse=True)
    ids = _on_fused(
        perceiver.fusion.keys, uk, voxel_instances(inv, inst.to(torch.int64), len(uk)), 0
    )
    sem = _semantic_truth(perceiver, inputs).numpy()
    cls = np.full(len(sem), -1, dtype=np.int64)
    ok = sem >= 0
    cls[ok] = SEMANTIC_TO_OBJECT[sem[ok]]
    return ids.numpy(), cls


def stream(
    perceivers: dict[str, OnlinePerceiver],
    frames: Iterable[Frame],
    recorder: Any | None = None,
    progress: bool = True,
    total: int | None = None,
    interrupted: list[bool] | None = None,
) -> tuple[list[Frame], dict[str, list[float]]]:
    """Feed every frame to every perceiver; log the first one's stream to ``recorder``.

    Ctrl-C (KeyboardInterrupt) ends the stream cleanly after the last complete step (a step
    is all-or-nothing in the perceiver); ``interrupted`` (a one-item list) is set to True.
    """
    seen: list[Frame] = []
    latency: dict[str, list[float]] = {k: [] for k in perceivers}
    main = next(iter(perceivers))
    inst = next((k for k, p in perceivers.items() if p.instances is not None), None)
    bar = tqdm(frames, total=total, desc="stream", unit="frame", disable=not progress)
    try:
        _stream_loop(perceivers, bar, recorder, seen, latency, main, inst)
    except KeyboardInterrupt:
        bar.close()
        if interrupted is not None:
            interrupted[:] = [True]
        tqdm.write(f"interrupted: stopping after {len(seen)} frame(s); writing the results")
    return seen, latency


def _stream_loop(
    perceivers: dict[str, OnlinePerceiver],
    bar: Any,
    recorder: Any | None,
    seen: list[Frame],
    latency: dict[str, list[float]],
    main: str,
    inst: str | None,
) -> None:
    for step, frame in enumerate(bar):
        states = {k: p.step(frame) for k, p in perceivers.items()}
        if states[main].skipped:
            continue
        seen.append(frame)
        for k, s in states.items():
            latency[k].append(s.latency_ms)
        bar.set_postfix({f"{k} ms": f"{v[-1]:.0f}" for k, v in latency.items()})
        if recorder is not None:
            recorder.log_frame(step, frame.rgb, frame.depth, frame.K, frame.T_wc, frame.semantic)
            recorder.log_metric(step, "latency_ms", states[main].latency_ms)
            detail = recorder.detail
            if step % detail.scene_every == 0:
                s = states[main]
                recorder.log_scene(step, s.points, s.labels if s.labels.min(initial=0) >= 0
                                   else None, s.colors, max_points=detail.scene_points)  # fmt: skip
                if len(s.boxes):
                    keep = s.box_scores >= 0.3
                    recorder.log_boxes(step, s.boxes[keep], s.box_classes[keep],
                                       s.box_scores[keep])  # fmt: skip
                if inst is not None:
                    log_instances(recorder, step, states[inst], max_points=detail.scene_points)


def log_instances(
    recorder: Any, step: int, s: Any, min_score: float = 0.3, max_points: int | None = None
) -> None:
    """Log a state's instances scored at least ``min_score`` (``world/instances``)."""
    keep = s.instance_scores >= min_score
    rows = np.full(len(keep) + 1, -1, dtype=np.int64)
    rows[:-1][keep] = np.arange(int(keep.sum()))
    ids = rows[s.instance_ids]  # -1 stays -1 (the last entry)
    recorder.log_instances(step, s.points, ids, s.instance_boxes[keep],
                           s.instance_classes[keep], s.instance_scores[keep],
                           max_points=max_points)  # fmt: skip


def _panels(
    perceivers: dict[str, OnlinePerceiver],
    gt: np.ndarray | None,
    camera: np.ndarray,
    gt_boxes: SceneBoxes | None,
    box_threshold: float,
    texts: dict[str, str],
    gt_instances: np.ndarray | None = None,
):
    from online3d.viz.render import ScenePanel

    panels = []
    instance_panels = []
    for name, p in perceivers.items():
        s = p.scene()
        if p.instances is not None:  # coloured by instance (a panel of its own)
            keep = s.instance_scores >= box_threshold
            ids = np.where(s.instance_ids >= 0, s.instance_ids, len(keep))
            shown = np.append(keep, False)[ids]
            instance_panels.append(ScenePanel(
                name if p.model is None else f"{name} instances", s.points,
                colors=colorize_instances(np.where(shown, ids, -1)),
                camera_path=camera, boxes=s.instance_boxes[keep],
                box_classes=s.instance_classes[keep], box_scores=s.instance_scores[keep],
                text=texts.get(name) if p.model is None else None,
            ))  # fmt: skip
            if p.model is None:
                continue
        keep = s.box_scores >= box_threshold
        labels = s.labels if p.model is not None else None
        rgb = None if labels is not None else (s.colors * 255).clip(0, 255).astype(np.uint8)
        panels.append(
            ScenePanel(
                name,
                s.points,
                labels=labels,
                colors=rgb,
                camera_path=camera,
                boxes=s.boxes[keep] if p.detector is not None else None,
                box_classes=s.box_classes[keep] if p.detector is not None else None,
                box_scores=s.box_scores[keep] if p.detector is not None else None,
                # (with an instance model its boxes are drawn in the instance panel)
                text=texts.get(name),
            )  # fmt: skip
        )
    first = next(iter(perceivers.values())).scene()
    boxes = classes = None
    if gt_boxes is not None:
        boxes, classes = gt_boxes.boxes, gt_boxes.classes
    if gt is not None:
        panels.append(ScenePanel("ground truth", first.points, labels=gt, camera_path=camera,
                                 boxes=boxes, box_classes=classes))  # fmt: skip
    elif panels:
        rgb = (first.colors * 255).clip(0, 255).astype(np.uint8)
        panels.append(ScenePanel("colour", first.points, colors=rgb, camera_path=camera))
    panels += instance_panels
    if gt_instances is not None and instance_panels:
        pts = instance_panels[0].points
        panels.append(ScenePanel("ground-truth instances", pts,
                                 colors=colorize_instances(np.where(gt_instances > 0,
                                                                    gt_instances, -1)),
                                 camera_path=camera))  # fmt: skip
    return panels


def run_perception(
    perceivers: dict[str, OnlinePerceiver],
    frames: Iterable[Frame],
    out_dir: Path,
    title: str,
    progress: bool = True,
    total: int | None = None,
    scene_boxes: SceneBoxes | None = None,
    min_box_points: int = 25,
    show_threshold: float = 0.3,
    live: Any | None = None,
    detail: Any = None,
) -> dict[str, Any]:
    """Stream, score (where labels exist), write ``scene.png``, ``stream.rrd``, ``summary.json``.

    Args:
        scene_boxes: GT boxes of the scene (by instance); with instance labels in the frames,
            detection is scored against the boxes of the objects the stream observed.
        show_threshold: boxes with a lower fused score are not drawn (they are scored).
        live: extra rerun sinks for a live viewer (``StreamRecorder(live=...)``).
        detail: what ``stream.rrd`` keeps (:data:`online3d.viz.recording.COMPACT` by default).

    Ctrl-C ends the stream and still writes all three files (``summary["interrupted"]``).
    """
    from online3d.viz.recording import COMPACT, StreamRecorder
    from online3d.viz.render import render_scene_views

    detail = COMPACT if detail is None else detail
    out_dir.mkdir(parents=True, exist_ok=True)
    interrupted = [False]
    with StreamRecorder(out_dir / "stream.rrd", live=live, detail=detail) as rec:
        seen, latency = stream(perceivers, frames, rec, progress, total, interrupted)
        main = next(iter(perceivers.values()))
        scene = main.scene()
        rec.log_scene(len(seen), scene.points, scene.labels if main.model else None, scene.colors,
                      max_points=detail.final_points)  # fmt: skip
        inst = next((p for p in perceivers.values() if p.instances is not None), None)
        if inst is not None:
            log_instances(rec, len(seen), inst.scene(), max_points=detail.final_points)
    if not seen:
        raise SystemExit("no valid frame in the stream: nothing to show")
    summary: dict[str, Any] = {"frames": len(seen), "interrupted": interrupted[0], "methods": {}}
    gt = None
    if main.model is not None and all(f.semantic is not None for f in seen):
        gt, _ = observed_ground_truth(main, seen)
    has_instance_truth = all(f.instance is not None and f.semantic is not None for f in seen)
    gt_inst = gt_cls = None
    gt_boxes = None
    if scene_boxes is not None and all(f.instance is not None for f in seen):
        inputs = [preprocess_frame(f, main.preprocess) for f in seen]
        gt_boxes = sequence_boxes(inputs, scene_boxes, min_box_points)
    for name, p in perceivers.items():
        entry: dict[str, Any] = {
            "median_latency_ms": float(np.median(latency[name])),
            "voxels": len(p.fusion),
        }
        if gt is not None and p.model is not None:
            g, _ = observed_ground_truth(p, seen)
            cm = ConfusionMatrix(len(SCANNET20))
            cm.update(p.fusion.labels().numpy(), g)
            entry["miou"], entry["macc"] = cm.miou(), cm.macc()
        if gt_boxes is not None and p.detector is not None:
            ev = DetectionEvaluator(len(SCANNET18))
            b = p.boxes
            ev.add_scene(b.boxes, b.scores, b.classes, torch.from_numpy(gt_boxes.boxes),
                         torch.from_numpy(gt_boxes.classes))  # fmt: skip
            res = ev.compute()
            entry["map25"], entry["map50"] = res["mAP@0.25"], res["mAP@0.5"]
            entry["boxes"] = int((b.scores >= show_threshold).sum())
        if p.instances is not None and has_instance_truth:
            if gt_inst is None:
                gt_inst, gt_cls = observed_instance_truth(p, seen)
            s = p.scene()
            masks = s.instance_masks  # overlapping, as the benchmark scores them
            iev = InstanceEvaluator(len(SCANNET18), class_names=list(SCANNET18))
            iev.add_scene(masks, s.instance_scores, s.instance_classes, gt_inst, gt_cls)
            res = iev.compute()
            entry["ap"], entry["ap50"], entry["ap25"] = res["AP"], res["AP@0.5"], res["AP@0.25"]
            entry["instances"] = int((s.instance_scores >= show_threshold).sum())
        summary["methods"][name] = entry
    camera = np.stack([f.T_wc[:3, 3] for f in seen])
    texts = {name: _describe(name, e) for name, e in summary["methods"].items()}
    panels = _panels(perceivers, gt, camera, gt_boxes, show_threshold, texts, gt_inst)
    render_scene_views(panels, out_dir / "scene.png", title=title, view="both")
    atomic_write_json(out_dir / "summary.json", summary, indent=2)
    return summary


def _describe(name: str, e: dict[str, Any]) -> str:
    parts = [f"{name}: {e['median_latency_ms']:.0f} ms/frame"]
    if "miou" in e:
        parts.append(f"mIoU {100 * e['miou']:.1f}")
    if "map25" in e:
        parts.append(f"mAP@25 {100 * e['map25']:.1f}")
    if "ap25" in e:
        parts.append(f"AP@25 {100 * e['ap25']:.1f}")
    return ", ".join(parts)


def _print_summary(summary: dict[str, Any], out_dir: Path) -> None:
    n = summary["frames"]
    print(f"\nresults (interrupted after {n} frames):" if summary.get("interrupted") else
          "\nresults:")  # fmt: skip
    for name, e in summary["methods"].items():
        line = f"  {name:<14} median {e['median_latency_ms']:6.1f} ms/frame"
        if "miou" in e:
            line += f"  mIoU {100 * e['miou']:5.1f}  mAcc {100 * e['macc']:5.1f}"
        if "map25" in e:
            line += f"  mAP@25 {100 * e['map25']:5.1f}  mAP@50 {100 * e['map50']:5.1f}"
        if "ap25" in e:
            line += (f"  instance AP {100 * e['ap']:5.1f}  AP@50 {100 * e['ap50']:5.1f}  "
                     f"AP@25 {100 * e['ap25']:5.1f}")  # fmt: skip
        print(line)
    print(f"wrote {out_dir / 'scene.png'}, {out_dir / 'stream.rrd'} (open with `rerun`), "
          f"{out_dir / 'summary.json'}")  # fmt: skip


def _print_saved(saved: dict[str, Any]) -> None:
    on, sv = saved["online"], saved["single-view"]
    print(f"  saved benchmark, the same models on {saved['scenes']} validation scenes (mean of "
          f"the {len(saved['columns'])} columns, {saved['metric']}): {on[0]} "
          f"{100 * on[1]:.1f}, {sv[0]} {100 * sv[1]:.1f}")  # fmt: skip


def run_demo_command(args: Any) -> int:
    from online3d.data.synth.generate import SynthConfig, SynthScene
    from online3d.viz.recording import DETAILS

    torch.set_num_threads(args.threads)
    t0 = time.perf_counter()
    args.checkpoint = check_run(args.checkpoint, "--checkpoint")
    det_online = check_run(args.detector, "--detector")
    if args.sv_checkpoint or args.sv_detector:  # separate single-view runs
        det_sv = args.sv_detector if args.sv_detector else None
        single_view = OnlinePerceiver.from_checkpoint(
            args.sv_checkpoint, args.device, args.points, detector=det_sv
        )
    else:  # the single-view models inside the (adapters-only) online runs
        single_view = OnlinePerceiver.from_checkpoint(
            args.checkpoint, args.device, args.points, detector=det_online, single_view=True
        )
    perceivers = {
        "online": OnlinePerceiver.from_checkpoint(
            args.checkpoint, args.device, args.points, detector=det_online
        ),
        "single-view": single_view,
    }
    inst = check_run(getattr(args, "instances", None), "--instances")
    if inst is not None:  # TD3D-SV inside the adapters-only online instance run
        for name, sv in (("online instances", False), ("single-view instances", True)):
            perceivers[name] = OnlinePerceiver.from_checkpoint(
                None, args.device, args.points, instances=inst, single_view=sv
            )
    scene = SynthScene.sample(args.seed, 0, SynthConfig(frames=args.frames, speed=DEMO_SPEED))
    print(
        f"demo: SynthRooms scene seed {args.seed} ({scene.room_type}, "
        f"{len(scene.objects)} objects), {args.frames} frames"
    )
    boxes, classes, instances = scene.boxes()
    out = Path(args.out)
    summary = run_perception(
        perceivers,
        scene.frames(),
        out,
        f"SynthRooms {scene.name}",
        progress=not args.quiet,
        total=args.frames,
        scene_boxes=SceneBoxes(boxes, classes, instances),
        detail=DETAILS[getattr(args, "detail", "compact")],
    )
    summary["seconds"] = time.perf_counter() - t0
    summary["scene"] = {"name": scene.name, "room_type": scene.room_type,
                        "objects": len(scene.objects)}  # fmt: skip
    runs = [r for r in (args.checkpoint, det_online, args.sv_checkpoint, args.sv_detector, inst)
            if r]  # fmt: skip
    summary["provenance"] = provenance(
        runs, None, data_seeds={"synth_seed": args.seed, "synth_index": 0, "frames": args.frames}
    )
    pairs = (("semseg", args.checkpoint), ("detection", det_online), ("instance", inst))
    saved = {t: saved_benchmark(c, t) for t, c in pairs}
    summary["saved_benchmark"] = {t: v for t, v in saved.items() if v is not None}
    atomic_write_json(out / "summary.json", summary, indent=2)
    _print_summary(summary, out)
    print("these figures are from this one scene; the numbers to trust are the benchmark's:")
    for v in summary["saved_benchmark"].values():
        _print_saved(v)
    if not summary["saved_benchmark"]:
        print("  (no saved benchmark row has these weights: see docs/benchmarks.md)")
    return 0
