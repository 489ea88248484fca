"""Steady-state step cost: the online perceiver against the single-view one on a long stream,
with a per-stage profile.

Streams one stream (a generated 200-keyframe SynthRooms scan, or ``--input`` any sequence the
readers know) through two perceivers holding the same semantic and detection models, online
(with their adapters and memories) and single-view (the same checkpoints without adapters),
with ``--full-block`` a third (online with the point adapters' block computed over every
neighbour voxel, as in training, instead of their default read at the frame's voxels),
rotating which goes first frame by frame, and records each step's wall time and the time
spent in each stage (forward hooks on each model, its image network, point network, early
fusion, head and every adapter; inclusive: a stage that runs inside another is counted in both;
"rest" is the step minus the two models' forwards: preprocessing, box decoding, scene
fusion). Medians over keyframes 1-20, 90-110 and 180-200 (1-based), the online / single-view
ratio per window, and the online step's drift (window 180-200 over window 1-20):

    .venv/bin/python benchmarks/bench_steady.py --full-block         # -> bench_steady.json
    .venv/bin/python benchmarks/bench_steady.py --input scan.sens --every 20

Timings are of this machine at the time: compare the ratios of one run. 2 threads, 20k points.
"""

from __future__ import annotations

import argparse
import itertools
import statistics
import sys
import time
from collections import defaultdict
from pathlib import Path
from typing import Any

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))

from online3d.eval.provenance import provenance  # noqa: E402
from online3d.fileio import atomic_write_json  # noqa: E402
from online3d.models.adapters.point_adapter import PointMemoryAdapter  # noqa: E402
from online3d.perceiver import OnlinePerceiver  # noqa: E402
from online3d.shipped import shipped_path  # noqa: E402

STREAM_SEED = 3
WINDOWS = {"1-20": (1, 20), "90-110": (90, 110), "180-200": (180, 200)}


class StageTimer:
    """Forward hooks that add each stage's wall time to ``self.step`` (seconds by name)."""

    def __init__(self, perceiver: OnlinePerceiver) -> None:
        self.step: dict[str, float] = defaultdict(float)
        self._start: dict[str, float] = {}
        self.handles = []
        for prefix, model in (("sem", perceiver.model), ("det", perceiver.detector)):
            if model is None:
                continue
            self._hook(prefix, model)  # the whole forward
            for name, mod in self._stages(model):
                self._hook(f"{prefix}.{name}", mod)

    @staticmethod
    def _stages(model: torch.nn.Module) -> list[tuple[str, torch.nn.Module]]:
        out = []
        for name in ("image_net", "point_net", "backbone", "fusion", "head"):
            mod = getattr(model, name, None)
            if isinstance(mod, torch.nn.Module):
                out.append((name, mod))
        adapters = getattr(model, "adapters", None)
        if adapters is not None:
            for kind in ("point", "image", "to2d"):
                for key, mod in getattr(adapters, kind).items():
                    out.append((f"adapter.{kind}{key}", mod))
        return out

    def _hook(self, name: str, mod: torch.nn.Module) -> None:
        def pre(*_: Any) -> None:
            self._start[name] = time.perf_counter()

        def post(*_: Any) -> None:
            self.step[name] += time.perf_counter() - self._start.pop(name)

        self.handles += [mod.register_forward_pre_hook(pre), mod.register_forward_hook(post)]

    def take(self) -> dict[str, float]:
        out, self.step = dict(self.step), defaultdict(float)
        return out


def _frames(args: argparse.Namespace) -> Any:
    if args.input:
        from online3d.data.readers import open_sequence

        kwargs = {"keyframe_interval": args.every} if args.every > 1 else {}
        return open_sequence(args.input, **kwargs), args.input
    from online3d.data.synth.generate import SynthConfig, SynthScene

    scene = SynthScene.sample(STREAM_SEED, 0, SynthConfig(frames=args.keyframes,
                                                          speed=(0.05, 0.2)))  # fmt: skip
    return scene.frames(), f"SynthRooms seed {STREAM_SEED} scene 0, {args.keyframes} keyframes"


def _median(rows: list[dict[str, float]], key: str, lo: int, hi: int) -> float | None:
    vals = [r[key] for r in rows[lo - 1 : hi] if key in r]
    return statistics.median(vals) if vals else None


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--semantic", default=str(shipped_path("semantic")), help="segmenter run")
    ap.add_argument("--detector", default=str(shipped_path("detection")), help="detector run")
    ap.add_argument("--input", default=None, help="a sequence (default: a generated stream)")
    ap.add_argument("--every", type=int, default=1, help="--input's keyframe interval")
    ap.add_argument("--keyframes", type=int, default=200, help="keyframes streamed")
    ap.add_argument("--points", type=int, default=20000, help="points per frame")
    ap.add_argument("--threads", type=int, default=2, help="torch threads")
    ap.add_argument("--full-block", action="store_true",
                    help="a third perceiver: the online one with the point adapters' block "
                         "over every neighbour voxel (read_at_frame off), timed in the same "
                         "run")  # fmt: skip
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks/results/bench_steady.json")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    perceivers = {
        kind: OnlinePerceiver.from_checkpoint(args.semantic, num_points=args.points,
                                              detector=args.detector, single_view=kind == "sv")
        for kind in ("online", "sv") + (("full",) if args.full_block else ())
    }  # fmt: skip
    if args.full_block:
        p = perceivers["full"]
        for model in (p.model, p.detector):
            for m in model.modules():
                if isinstance(m, PointMemoryAdapter):
                    m.read_at_frame = False
    timers = {k: StageTimer(p) for k, p in perceivers.items()}
    frames, source = _frames(args)
    rows: dict[str, list[dict[str, float]]] = {k: [] for k in perceivers}
    kinds = list(perceivers)
    for i, frame in enumerate(itertools.islice(frames, args.keyframes)):
        order = kinds[i % len(kinds):] + kinds[: i % len(kinds)]  # who goes first rotates
        for kind in order:
            t0 = time.perf_counter()
            state = perceivers[kind].step(frame)
            total = time.perf_counter() - t0
            if state.skipped:
                continue
            stages = timers[kind].take()
            models = stages.get("sem", 0.0) + stages.get("det", 0.0)
            rows[kind].append({"step": total, **stages, "rest": total - models})
        if i % 20 == 19:
            print(f"keyframe {i + 1}: online {1000 * rows['online'][-1]['step']:.0f} ms, "
                  f"single-view {1000 * rows['sv'][-1]['step']:.0f} ms", flush=True)  # fmt: skip
    n = min(len(r) for r in rows.values())
    windows = {w: (lo, min(hi, n)) for w, (lo, hi) in WINDOWS.items() if lo <= n}
    result: dict[str, Any] = {"benchmark": "bench_steady", "source": source,
                              "kinds": kinds,
                              "points": args.points, "threads": args.threads,
                              "keyframes": n, "windows": {}}  # fmt: skip
    keys = sorted({k for r in rows["online"] for k in r} | {k for r in rows["sv"] for k in r})
    for w, (lo, hi) in windows.items():
        entry = {kind: {k: _median(rows[kind], k, lo, hi) for k in keys} for kind in rows}
        entry["ratio"] = entry["online"]["step"] / entry["sv"]["step"]
        if "full" in entry:
            entry["full_over_online"] = entry["full"]["step"] / entry["online"]["step"]
        result["windows"][w] = entry
    first, last = next(iter(windows)), list(windows)[-1]
    result["online_drift"] = (result["windows"][last]["online"]["step"]
                              / result["windows"][first]["online"]["step"])  # fmt: skip
    result["steps_ms"] = {k: [round(1000 * r["step"], 2) for r in v] for k, v in rows.items()}
    result["provenance"] = provenance([args.semantic, args.detector], None, command=sys.argv)
    print(f"{'window':>8} {'online':>9} {'single-view':>12} {'ratio':>6}")
    for w, e in result["windows"].items():
        extra = (f"  full block {1000 * e['full']['step']:.0f} ms "
                 f"({e['full_over_online']:.2f} x online)" if "full" in e else "")
        print(f"{w:>8} {1000 * e['online']['step']:7.0f} ms {1000 * e['sv']['step']:9.0f} ms "
              f"{e['ratio']:6.2f}{extra}")  # fmt: skip
    print(f"online drift ({last} / {first}): {result['online_drift']:.2f}")
    atomic_write_json(args.out, result, indent=1)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
