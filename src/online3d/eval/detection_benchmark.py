"""The online detection benchmark (paper Table 3, detection rows): rooms split into 1/5/10
sequences or sequences of 5/10/15 keyframes; memory and box fusion reset per sequence; each
sequence scored (AP@0.25 / AP@0.5) against the boxes of the objects it observed.

Rows are checkpoints: an offline detector (point-only, stage 0, run once on each sequence's
concatenated points), FCAF3D-SV (frame by frame + box fusion) and FCAF3D-SV + adapters
(online, memory + box fusion). The settings, the method rows and the splits are those of the
semseg benchmark (:mod:`online3d.eval.benchmark`), and so are the per-row preprocessing (the
run's ``data.test`` with the table's points per frame), the per-row provenance and the atomic,
append-safe writing of the results.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch
from tqdm import tqdm

from online3d.data.classes import SCANNET18
from online3d.data.dataset import list_scenes, load_scene_boxes
from online3d.data.preprocess import PreprocessConfig
from online3d.data.readers import ScanNetExportReader
from online3d.eval.benchmark import (
    Method,
    merge_results,
    method_preprocess,
    method_rows,
    parse_methods,
    read_for_append,
    save_result,
    select_settings,
    task_protocol,
)
from online3d.eval.detection import DetectionEvaluator
from online3d.eval.detection_eval import (
    json_safe,
    load_detector,
    predict_frames,
    run_detector_sequence,
    run_offline_sequence,
    sequence_boxes,
)
from online3d.eval.sequences import PROTOCOLS, preprocess_many, protocol_frames, split_sequences


def _load_models(
    methods: list[Method], device: str, table: PreprocessConfig
) -> tuple[dict[str, Any], int, dict[str, PreprocessConfig]]:
    """Models, the first run's ``min_box_points`` and each row's preprocessing."""
    models: dict[str, Any] = {}
    pres: dict[str, PreprocessConfig] = {}
    min_points = None
    for m in methods:
        model, cfg = load_detector(m.run, device)
        if m.kind == "online" and not model.online:
            raise ValueError(f"{m.name}: {m.run} has no adapters but is listed as online")
        if m.kind == "offline" and getattr(model, "image_net", None) is not None:
            raise ValueError(
                f"{m.name}: {m.run} uses images; an offline row needs a point-only (stage 0) "
                "detector"
            )
        models[m.name] = model
        pres[m.name] = method_preprocess(cfg, table)
        min_points = cfg.data.min_box_points if min_points is None else min_points
    assert min_points is not None
    return models, min_points, pres


def run_detection_benchmark(
    methods: list[Method],
    data_root: str | Path,
    preprocess: PreprocessConfig,
    max_scenes: int | None = None,
    keyframe_interval: int = 1,
    device: str = "cpu",
    progress: bool = True,
    min_box_points: int | None = None,
    score_threshold: float = 0.01,
    label_map: str | None = None,
    command: Sequence[str] | None = None,
    columns: Sequence[str] | None = None,
    max_keyframes: int | None = PROTOCOLS["detection"].max_keyframes,
) -> dict[str, Any]:
    """Every method on every setting of :data:`online3d.eval.benchmark.SETTINGS`.

    Args:
        max_keyframes: cap a room's keyframes (:func:`~online3d.eval.sequences.authors_keyframes`)
            before splitting; the authors' detection test takes every keyframe (None).
        methods: rows (checkpoint folders of detection runs).
        data_root: folder of validation scenes (ScanNet layout with boxes).
        preprocess: the table's sampling: every row uses its ``num_points``; the rest (image
            size, depth range) comes from each run's ``data.test``.
        min_box_points: points of a sequence on an object for its box to count (default: the
            first method's ``data.min_box_points``).
        score_threshold: per-frame box decoding threshold.
        command: the command line recorded in each row's provenance (default ``sys.argv``).
        columns: only these settings (:func:`~online3d.eval.benchmark.select_settings`).

    Returns:
        ``{"task": "detection", "columns", "methods", "scenes", "results": {method: {setting:
        DetectionEvaluator.compute()}}, ...}``.
    """
    if not methods:
        raise ValueError("run_detection_benchmark: no methods")
    settings = select_settings(columns)
    scenes = list_scenes(data_root, max_scenes)
    models, cfg_points, pres = _load_models(methods, device, preprocess)
    min_pts = cfg_points if min_box_points is None else min_box_points
    num_classes = next(iter(models.values())).num_classes
    evs = {(m.name, s[0]): DetectionEvaluator(num_classes) for m in methods for s in settings}
    sequences = {s[0]: 0 for s in settings}
    t0 = time.perf_counter()
    bar = tqdm(total=len(scenes) * len(methods), desc="benchmark", disable=not progress)
    for scene in scenes:
        reader = ScanNetExportReader(scene, label_map=label_map,
                                     keyframe_interval=keyframe_interval)  # fmt: skip
        per_pre = preprocess_many(protocol_frames(reader, max_keyframes), pres.values())
        n_frames = len(next(iter(per_pre.values())))
        boxes = load_scene_boxes(scene, label_map)
        splits = {label: split_sequences(n_frames, mode, value)
                  for label, mode, value in settings}  # fmt: skip
        for label, seqs in splits.items():
            sequences[label] += len(seqs)
        for m in methods:
            model = models[m.name]
            inputs = per_pre[pres[m.name]]
            cached = None
            if m.kind == "sv":  # per-frame boxes do not depend on the split: decode once
                cached, _ = predict_frames(
                    model, inputs, online=False, score_threshold=score_threshold, device=device
                )
            for label, seqs in splits.items():
                for seq in seqs:
                    part = [inputs[i] for i in seq]
                    if m.kind == "offline":
                        res = run_offline_sequence(model, part, score_threshold, device=device)
                    else:
                        res = run_detector_sequence(
                            model, part, online=m.kind == "online",
                            score_threshold=score_threshold, device=device,
                            cached=None if cached is None else [cached[i] for i in seq],
                        )  # fmt: skip
                    gt = sequence_boxes(part, boxes, min_pts)
                    evs[(m.name, label)].add_scene(res.boxes, res.scores, res.classes,
                                                   gt.boxes, gt.classes)  # fmt: skip
            bar.update(1)
    bar.close()
    return {
        "task": "detection",
        "data": str(data_root),
        "scenes": [s.name for s in scenes],
        "num_points": preprocess.num_points,
        "max_keyframes": max_keyframes,
        "min_box_points": min_pts,
        "classes": list(SCANNET18[:num_classes]),
        "columns": [s[0] for s in settings],
        "sequences": sequences,
        "methods": method_rows(methods, pres, data_root, command),
        "seconds": time.perf_counter() - t0,
        "results": {
            m.name: {s[0]: evs[(m.name, s[0])].compute() for s in settings} for m in methods
        },
    }


def _pct(x: float | None) -> str:
    return "-" if x is None or math.isnan(x) else f"{100 * x:.1f}"


def format_pair_table(result: dict[str, Any], a: str, b: str, caption: str) -> str:
    """Plain-text table of a benchmark result: one row per method, ``a / b`` (%) per setting."""
    cols = result["columns"]
    width = max(len("method"), *(len(n) for n in result["results"])) + 2
    head = "method".ljust(width) + "".join(c.rjust(14) for c in cols)
    lines = [head, "-" * len(head)]
    for name, per in result["results"].items():
        cells = [f"{_pct(per[c][a])} / {_pct(per[c][b])}" for c in cols]
        lines.append(name.ljust(width) + "".join(x.rjust(14) for x in cells))
    lines.append(caption)
    return "\n".join(lines)


def format_detection_benchmark(result: dict[str, Any]) -> str:
    """Plain-text table: one row per method, ``mAP@0.25 / mAP@0.5`` (%) per setting."""
    return format_pair_table(result, "mAP@0.25", "mAP@0.5", "(mAP@0.25 / mAP@0.5, %)")


def save_json_result(
    out: Path,
    result: dict[str, Any],
    earlier: dict[str, Any] | None,
    digest: str | None,
    append: bool,
    table_of: Any,
) -> dict[str, Any]:
    """Merge ``result`` (NaN-free) onto the rows saved before (``--append``), print its table
    (``table_of(result)``) and save it atomically; returns the saved result."""
    if earlier is not None:
        result = merge_results(earlier, result, str(out.with_suffix(".json")))
    table = table_of(result)
    print(table)
    result["table"] = table
    save_result(out, json_safe(result), append, digest)
    return result


PLOTS = {"mAP@0.25": "", "mAP@0.5": "_map50"}  # metric -> PNG name tag beside the table


def plot_metrics(result: dict[str, Any], out: Path, plots: dict[str, str]) -> list[Path]:
    """A PNG per metric beside the table ``out`` (a path without suffix): tag "" is
    ``<out>.png``, any other ``<out><tag>.png``. Returns the paths, in ``plots``' order."""
    paths = []
    for key, tag in plots.items():
        path = out.with_suffix(".png") if not tag else out.with_name(out.name + tag + ".png")
        plot_result(result, key, path)
        paths.append(path)
    return paths


def plot_result(result: dict[str, Any], key: str, path: Path) -> None:
    """One benchmark metric as a PNG (a line per method over the columns)."""
    from online3d.viz.plots import plot_benchmark

    def pct(x: float | None) -> float | None:
        return None if x is None or math.isnan(x) else 100 * x

    rows = {n: [pct(p[c][key]) for c in result["columns"]] for n, p in result["results"].items()}
    plot_benchmark({"columns": result["columns"], "rows": rows, "metric": f"{key} (%)"}, path)


def run_detection_benchmark_command(args: Any) -> int:
    """``online3d benchmark --task detection``: the argparse namespace of the semseg benchmark
    (data, method, points, max_scenes, keyframe_interval, out, append, device, threads, quiet;
    ``command_line`` optional)."""
    methods = parse_methods(list(args.method or []))
    torch.set_num_threads(args.threads)
    proto = task_protocol("detection", args)
    pre = PreprocessConfig(num_points=proto.num_points)
    out = Path(args.out)
    earlier, digest = read_for_append(out) if args.append else (None, None)
    result = run_detection_benchmark(methods, args.data, pre, args.max_scenes,
                                     args.keyframe_interval, args.device,
                                     progress=not args.quiet,
                                     command=getattr(args, "command_line", None),
                                     columns=getattr(args, "columns", None),
                                     max_keyframes=proto.max_keyframes)  # fmt: skip
    result = save_json_result(
        out, json_safe(result), earlier, digest, args.append, format_detection_benchmark
    )
    png25, png50 = plot_metrics(result, out, PLOTS)
    print(f"wrote {out.with_suffix('.json')}, {png25} and {png50}")
    return 0
