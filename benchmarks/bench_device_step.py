"""The online step vs the single-view step of every task on one device, in frames per second.

For each task, the shipped online model and its single-view model (the same checkpoint
without the adapters) stream the same SynthRooms keyframes at ``--points`` points per frame;
after ``--warmup`` keyframes the next ``--timed`` steps of each are timed (CUDA synchronised
around every step), alternating the two models. The instance step includes the mask stage
on every fused box (what reading ``SceneState.instance_ids`` after every frame costs).
``benchmarks/gpu_check.sh`` runs it on a GPU; on the CPU it runs too (slowly):

    .venv/bin/python benchmarks/bench_device_step.py --device cuda --out /tmp/step.json

Prints a table, writes the JSON (with provenance) to ``--out``.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import torch

from online3d.data.preprocess import PreprocessConfig, collate, preprocess_frame
from online3d.data.synth.generate import SynthConfig, SynthScene
from online3d.eval.provenance import provenance
from online3d.factory.runs import load_detector, load_instance_segmenter, load_segmenter
from online3d.fileio import atomic_write_json
from online3d.shipped import shipped_path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
from bench_latency import InstanceStep, step_fn  # noqa: E402

SHIPPED = {
    "semseg": shipped_path("semantic"),
    "detection": shipped_path("detection"),
    "instance": shipped_path("instance"),
}
LOADERS = {"semseg": load_segmenter, "detection": load_detector,
           "instance": load_instance_segmenter}  # fmt: skip
SEED = 3


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def time_task(task: str, device: torch.device, args: argparse.Namespace) -> dict:
    """Median step times (ms) of the online and the single-view model of ``task``."""
    models = {kind: LOADERS[task](SHIPPED[task], str(device), single_view=kind == "sv")[0]
              for kind in ("online", "sv")}  # fmt: skip
    step = {k: (InstanceStep(m) if task == "instance" else step_fn(task, m))
            for k, m in models.items()}  # fmt: skip
    states = {k: m.new_state() for k, m in models.items()}
    scene = SynthScene.sample(SEED, 0, SynthConfig(frames=args.warmup + args.timed,
                                                   speed=(0.05, 0.2)))  # fmt: skip
    pre = PreprocessConfig(num_points=args.points)
    ms: dict[str, list[float]] = {k: [] for k in models}
    with torch.no_grad():
        for i, frame in enumerate(scene.frames()):
            b = collate([preprocess_frame(frame, pre)]).to(device)
            for k in models:
                _sync(device)
                t0 = time.perf_counter()
                step[k](b, states[k])
                _sync(device)
                if i >= args.warmup:
                    ms[k].append(1000 * (time.perf_counter() - t0))
    on, sv = statistics.median(ms["online"]), statistics.median(ms["sv"])
    return {
        "online_ms": on, "sv_ms": sv, "online_fps": 1000 / on, "sv_fps": 1000 / sv,
        "online_over_sv": on / sv, "checkpoint": str(SHIPPED[task].relative_to(ROOT)),
    }  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default="cuda")
    ap.add_argument("--tasks", nargs="+", default=list(SHIPPED), choices=list(SHIPPED))
    ap.add_argument("--points", type=int, default=20000)
    ap.add_argument("--warmup", type=int, default=20, help="keyframes streamed before timing")
    ap.add_argument("--timed", type=int, default=20, help="timed steps per model")
    ap.add_argument("--out", required=True)
    args = ap.parse_args()
    device = torch.device(args.device)
    rows = {t: time_task(t, device, args) for t in args.tasks}
    name = torch.cuda.get_device_name(device) if device.type == "cuda" else "cpu"
    print(f"{'task':<11}{'online ms':>11}{'SV ms':>9}{'online fps':>12}{'SV fps':>9}"
          f"{'online/SV':>11}   ({name}, {args.points} points)")  # fmt: skip
    for t, r in rows.items():
        print(f"{t:<11}{r['online_ms']:>11.1f}{r['sv_ms']:>9.1f}{r['online_fps']:>12.1f}"
              f"{r['sv_fps']:>9.1f}{r['online_over_sv']:>11.2f}")  # fmt: skip
    atomic_write_json(Path(args.out), {
        "benchmark": "device_step", "device": name, "points": args.points,
        "warmup_keyframes": args.warmup, "timed_steps": args.timed, "tasks": rows,
        "provenance": provenance([str(p) for p in SHIPPED.values()], None,
                                 data_seeds={"generator": "synthrooms (in memory)", "seed": SEED}),
    }, indent=2)  # fmt: skip
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
