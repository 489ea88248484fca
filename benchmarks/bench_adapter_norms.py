"""Do the adapters' batch norms hide what they learnt? The online detector with its adapters'
batch norms on each frame's batch statistics (as in stage-2 training) against the same
weights on the running statistics (as every benchmark runs them), beside its single-view model
and any other ``--extra`` online runs, on the detection benchmark.

In training every adapter norm normalises the frame's own rows; at test it uses running
statistics gathered over 8-keyframe training clips, while test sequences run up to 120
keyframes and the max-merged memory's features grow with the views. Were that mismatch what
keeps the adapters' gain from the benchmark, the batch-statistics row would score above the
running-statistics one. (Momentum is set to 0, so the running statistics stay as loaded.)

    .venv/bin/python benchmarks/bench_adapter_norms.py \
        --online src/online3d/assets/det_synth_online_adapters_sv30ft_seed1 \
        --sv runs/det_synth_sv_rooms30_ft \
        --extra "recipe 2, frozen norms=runs/det_synth_online_sv30ft_frozenbn"
    # -> benchmarks/results/adapter_norms_detection.json
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))

import online3d.eval.detection_benchmark as db  # noqa: E402
from online3d.data.preprocess import PreprocessConfig  # noqa: E402
from online3d.eval.benchmark import Method  # noqa: E402
from online3d.eval.sequences import PROTOCOLS  # noqa: E402
from online3d.fileio import atomic_write_json  # noqa: E402

BATCH_STATS = "@batch-stats"
"""Suffix of a run path whose adapters run with batch statistics."""


def batch_statistics(model: torch.nn.Module) -> torch.nn.Module:
    """``model`` with every adapter in train mode (so their norms read the batch and the point
    adapters compute their block over every neighbour voxel, as in training) and every norm's
    momentum 0 (the running statistics are not changed)."""
    for part in (model.adapters.point, model.adapters.image, model.adapters.to2d):
        for adapter in part.values():
            adapter.train()
    for m in model.modules():
        if isinstance(m, torch.nn.modules.batchnorm._BatchNorm):
            m.momentum = 0.0
    return model


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--online", required=True, help="an online detection run")
    ap.add_argument("--sv", required=True, help="its single-view run")
    ap.add_argument("--extra", nargs="*", default=[], help="more online rows, NAME=RUN")
    ap.add_argument("--data", default="data/synth_val12")
    ap.add_argument("--columns", nargs="+", default=["1 seq", "len 10"])
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out", type=Path,
                    default=ROOT / "benchmarks/results/adapter_norms_detection.json")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)

    load = db.load_detector

    def load_detector(run: str, device: str) -> tuple[Any, Any]:
        path = str(run)
        model, cfg = load(path.removesuffix(BATCH_STATS), device)
        return (batch_statistics(model) if path.endswith(BATCH_STATS) else model), cfg

    db.load_detector = load_detector
    methods = [Method("FCAF3D-SV (the shipped detector's)", args.sv, "sv"),
               Method("online, adapter norms on running statistics (as benchmarked)", args.online,
                      "online"),
               Method("online, adapter norms on each frame's batch statistics",
                      args.online + BATCH_STATS, "online")]
    methods += [Method(*spec.split("=", 1), "online") for spec in args.extra]
    pre = PreprocessConfig(num_points=PROTOCOLS["detection"].num_points)
    result = db.run_detection_benchmark(methods, args.data, pre, columns=args.columns,
                                        command=sys.argv)  # fmt: skip
    for name, cols in result["results"].items():
        cells = [f"{100 * v['mAP@0.25']:.1f} / {100 * v['mAP@0.5']:.1f}" for v in cols.values()]
        print(f"{name:40s} " + "  ".join(cells))
    atomic_write_json(args.out, db.json_safe(result))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
