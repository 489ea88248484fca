"""What perfect per-frame detection would score in the online detection benchmark: the
ceiling that frame-by-frame boxes and box fusion put on a detector, with and without memory.

Every row replaces the detector by ground truth and keeps the rest of the benchmark (the same
sampled points per frame, sequence splits, box fusion and scoring against the amodal boxes of
the objects a sequence observed):

- **frame oracle**: every frame gives, for each object with at least ``--min-points`` of its
  sampled points, the box of those points, with the right class (a perfect single-view
  detector of what the frame shows);
- **memory oracle**: the same with the object's points accumulated over the sequence so far
  (a perfect detector with a perfect memory of the sequence);
- **amodal oracle**: every frame gives the full ground-truth box of each object it shows
  (checks that fusion and scoring lose nothing).

All boxes score 1. So the gap between the frame and memory rows is what memory can add on a
data set at most, for boxes read from points; between the frame oracle and FCAF3D-SV is the
detector's own error.

    .venv/bin/python benchmarks/bench_oracle.py --data data/synth_val
    # -> benchmarks/results/oracle_detection.json
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))

from online3d.data.dataset import SceneBoxes, list_scenes, load_scene_boxes  # noqa: E402
from online3d.data.preprocess import FrameInput, PreprocessConfig  # noqa: E402
from online3d.data.readers import ScanNetExportReader  # noqa: E402
from online3d.eval.benchmark import select_settings  # noqa: E402
from online3d.eval.detection import DetectionEvaluator  # noqa: E402
from online3d.eval.detection_eval import fuse_predictions, json_safe, sequence_boxes  # noqa: E402
from online3d.eval.provenance import provenance  # noqa: E402
from online3d.eval.sequences import preprocess_many, split_sequences  # noqa: E402
from online3d.fileio import atomic_write_json  # noqa: E402

ORACLES = ("frame oracle", "memory oracle", "amodal oracle")


def _boxes_of_points(
    points: np.ndarray, ids: np.ndarray, gt: SceneBoxes, min_points: int
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(boxes (K, 6), scores (K,), classes (K,)) of the instances with >= min_points points:
    the axis-aligned box of their points, score 1, their GT class."""
    cls_of = dict(zip(gt.instances.tolist(), gt.classes.tolist(), strict=True))
    out = []
    classes = []
    for i in np.unique(ids):
        if i <= 0 or int(i) not in cls_of:
            continue
        p = points[ids == i]
        if len(p) < min_points:
            continue
        out.append(np.concatenate([p.min(axis=0), p.max(axis=0)]))
        classes.append(cls_of[int(i)])
    b = torch.as_tensor(np.array(out, dtype=np.float32).reshape(-1, 6))
    return b, torch.ones(len(b)), torch.as_tensor(np.array(classes, dtype=np.int64))


def oracle_frames(
    frames: list[FrameInput], gt: SceneBoxes, min_points: int
) -> dict[str, list[tuple[torch.Tensor, torch.Tensor, torch.Tensor]]]:
    """Per-frame predictions of each oracle row over one sequence."""
    rows: dict[str, list] = {k: [] for k in ORACLES}
    seen_p: list[np.ndarray] = []
    seen_i: list[np.ndarray] = []
    for f in frames:
        assert f.instances is not None, "oracle rows need instance ids (instance-filt/)"
        p, i = f.points.numpy(), f.instances.numpy()
        rows["frame oracle"].append(_boxes_of_points(p, i, gt, min_points))
        seen_p.append(p)
        seen_i.append(i)
        rows["memory oracle"].append(
            _boxes_of_points(np.concatenate(seen_p), np.concatenate(seen_i), gt, min_points)
        )
        vis = gt.observed(i, min_points)
        rows["amodal oracle"].append(
            (
                torch.as_tensor(vis.boxes),
                torch.ones(len(vis.boxes)),
                torch.as_tensor(vis.classes),
            )
        )
    return rows


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default="data/synth_val")
    ap.add_argument("--points", type=int, default=20000)
    ap.add_argument("--min-points", type=int, default=25, help="the benchmark's min_box_points")
    ap.add_argument("--columns", nargs="+", default=None, help="default: all six")
    ap.add_argument("--max-scenes", type=int, default=None)
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks/results/oracle_detection.json")
    args = ap.parse_args()

    settings = select_settings(args.columns)
    pre = PreprocessConfig(num_points=args.points)
    scenes = list_scenes(args.data, args.max_scenes)
    evs = {(r, s[0]): DetectionEvaluator(18) for r in ORACLES for s in settings}
    t0 = time.perf_counter()
    for scene in scenes:
        inputs = preprocess_many(ScanNetExportReader(scene), [pre])[pre]
        boxes = load_scene_boxes(scene)
        for label, mode, value in settings:
            for seq in split_sequences(len(inputs), mode, value):
                part = [inputs[i] for i in seq]
                gt = sequence_boxes(part, boxes, args.min_points)
                for row, preds in oracle_frames(part, boxes, args.min_points).items():
                    b, s, c = fuse_predictions(preds)
                    evs[(row, label)].add_scene(b, s, c, gt.boxes, gt.classes)
        print(f"{scene.name}: {len(inputs)} frames", flush=True)
    results = {r: {s[0]: evs[(r, s[0])].compute() for s in settings} for r in ORACLES}
    cols = [s[0] for s in settings]
    print("row".ljust(16) + "".join(c.rjust(14) for c in cols))
    for r in ORACLES:
        cells = [
            f"{100 * results[r][c]['mAP@0.25']:.1f} / {100 * results[r][c]['mAP@0.5']:.1f}"
            for c in cols
        ]
        print(r.ljust(16) + "".join(x.rjust(14) for x in cells))
    print("(mAP@0.25 / mAP@0.5, %)")
    summary = {
        r: {c: {k: results[r][c][k] for k in ("mAP@0.25", "mAP@0.5")} for c in cols}
        for r in ORACLES
    }
    atomic_write_json(
        args.out,
        json_safe(
            {
                "benchmark": "oracle_detection",
                "data": str(args.data),
                "scenes": [s.name for s in scenes],
                "num_points": args.points,
                "min_box_points": args.min_points,
                "columns": cols,
                "results": summary,
                "provenance": provenance(
                    [], args.data, ["benchmarks/bench_oracle.py", *sys.argv[1:]]
                ),
                "seconds": time.perf_counter() - t0,
            }
        ),
    )
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
