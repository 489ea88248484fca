"""The online instance-segmentation benchmark (paper Table 3, instance rows): the settings,
method rows, per-row preprocessing, provenance and append-safe saving of the other two tasks;
each sequence streamed through :func:`online3d.eval.instance_eval.run_instance_sequence`
(memories and box history reset per sequence) and scored with ScanNet-style instance AP on
its accumulated sampled points.

Rows: ``sv`` (TD3D-SV: per-frame boxes fused, masks from the memory of its own stride-1
features), ``online`` (TD3D-SV + adapters) and ``offline`` (point-only TD3D trained on
reconstructed scenes, stage 0, run once on each sequence's concatenated points).
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch
from tqdm import tqdm

from online3d.data.classes import SCANNET18
from online3d.data.dataset import list_scenes
from online3d.data.preprocess import PreprocessConfig
from online3d.data.readers import ScanNetExportReader
from online3d.eval.benchmark import (
    Method,
    method_preprocess,
    method_rows,
    parse_methods,
    read_for_append,
    select_settings,
    task_protocol,
)
from online3d.eval.detection_benchmark import format_pair_table, plot_metrics, save_json_result
from online3d.eval.detection_eval import json_safe
from online3d.eval.instance import InstanceEvaluator
from online3d.eval.instance_eval import (
    run_instance_sequence,
    run_offline_instance_sequence,
    sequence_instance_truth,
)
from online3d.eval.sequences import PROTOCOLS, preprocess_many, protocol_frames, split_sequences
from online3d.factory.runs import load_instance_segmenter


def run_instance_benchmark(
    methods: list[Method],
    data_root: str | Path,
    preprocess: PreprocessConfig,
    max_scenes: int | None = None,
    keyframe_interval: int = 1,
    device: str = "cpu",
    progress: bool = True,
    label_map: str | None = None,
    command: Sequence[str] | None = None,
    columns: Sequence[str] | None = None,
    loader: Any = load_instance_segmenter,
    max_keyframes: int | None = PROTOCOLS["instance"].max_keyframes,
) -> dict[str, Any]:
    """Every method on the selected settings; ``loader(run, device)`` gives (model, config).

    A room's keyframes are first capped to ``max_keyframes`` (the authors' 50, by
    :func:`~online3d.eval.sequences.authors_keyframes`; None for every keyframe), then split.

    Returns:
        ``{"task": "instance", "columns", "methods", "scenes", "results": {method: {setting:
        InstanceEvaluator.compute()}}, ...}``.
    """
    if not methods:
        raise ValueError("run_instance_benchmark: no methods")
    settings = select_settings(columns)
    scenes = list_scenes(data_root, max_scenes)
    models, pres = {}, {}
    for m in methods:
        model, cfg = loader(m.run, device)
        if m.kind == "online" and not model.online:
            raise ValueError(f"{m.name}: {m.run} has no adapters but is listed as online")
        if m.kind == "offline" and model.detector.image_net is not None:
            raise ValueError(
                f"{m.name}: {m.run} uses images; an offline row needs a point-only (stage 0) "
                "instance model"
            )
        models[m.name] = model
        pres[m.name] = method_preprocess(cfg, preprocess)
    names = list(SCANNET18[: next(iter(models.values())).num_classes])
    evs = {
        (m.name, s[0]): InstanceEvaluator(len(names), class_names=names)
        for m in methods
        for s in settings
    }
    sequences = {s[0]: 0 for s in settings}
    t0 = time.perf_counter()
    bar = tqdm(total=len(scenes) * len(methods), desc="benchmark", disable=not progress)
    for scene in scenes:
        reader = ScanNetExportReader(scene, label_map=label_map,
                                     keyframe_interval=keyframe_interval)  # fmt: skip
        per_pre = preprocess_many(protocol_frames(reader, max_keyframes), pres.values())
        n_frames = len(next(iter(per_pre.values())))
        splits = {label: split_sequences(n_frames, mode, value)
                  for label, mode, value in settings}  # fmt: skip
        for label, seqs in splits.items():
            sequences[label] += len(seqs)
        for m in methods:
            inputs = per_pre[pres[m.name]]
            for label, seqs in splits.items():
                for seq in seqs:
                    part = [inputs[i] for i in seq]
                    if m.kind == "offline":
                        res = run_offline_instance_sequence(models[m.name], part, device)
                    else:
                        res = run_instance_sequence(models[m.name], part, device=device)
                    ids, cls = sequence_instance_truth(part)
                    evs[(m.name, label)].add_scene(
                        res.masks.numpy(), res.scores.numpy(), res.classes.numpy(), ids, cls
                    )
            bar.update(1)
    bar.close()
    return {
        "task": "instance",
        "data": str(data_root),
        "scenes": [s.name for s in scenes],
        "num_points": preprocess.num_points,
        "max_keyframes": max_keyframes,
        "classes": names,
        "columns": [s[0] for s in settings],
        "sequences": sequences,
        "methods": method_rows(methods, pres, data_root, command),
        "seconds": time.perf_counter() - t0,
        "results": {
            m.name: {s[0]: evs[(m.name, s[0])].compute() for s in settings} for m in methods
        },
    }


PLOTS = {"AP@0.25": "", "AP@0.5": "_ap50"}  # metric -> PNG name tag beside the table


def format_instance_benchmark(result: dict[str, Any]) -> str:
    """Plain-text table: one row per method, ``AP@0.25 / AP@0.5`` (%) per setting (the
    paper's Table 3 figures for instances)."""
    return format_pair_table(result, "AP@0.25", "AP@0.5", "(instance AP@0.25 / AP@0.5, %)")


def run_instance_benchmark_command(args: Any) -> int:
    """``online3d benchmark --task instance`` (the arguments of the other two tasks)."""
    methods = parse_methods(list(args.method or []))
    torch.set_num_threads(args.threads)
    proto = task_protocol("instance", args)
    pre = PreprocessConfig(num_points=proto.num_points)
    out = Path(args.out)
    earlier, digest = read_for_append(out) if args.append else (None, None)
    result = run_instance_benchmark(
        methods, args.data, pre, args.max_scenes, args.keyframe_interval, args.device,
        progress=not args.quiet, command=getattr(args, "command_line", None),
        columns=getattr(args, "columns", None), max_keyframes=proto.max_keyframes,
    )  # fmt: skip
    result = save_json_result(
        out, json_safe(result), earlier, digest, args.append, format_instance_benchmark
    )
    png25, png50 = plot_metrics(result, out, PLOTS)
    print(f"wrote {out.with_suffix('.json')}, {png25} and {png50}")
    return 0
