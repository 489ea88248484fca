"""Inference step time of a baseline commit's code against this checkout's, in one run.

Both versions stream the same keyframes with the same weights: this checkout's code and the
baseline's (checked out into a temporary git worktree) each run in a worker process that holds
a single-view and an online perceiver (semantics + detection, ``--points`` per frame,
``--threads`` torch threads). The parent writes the stream once (``.npz`` per keyframe: colour,
depth, intrinsics, pose), then for every keyframe asks one worker, then the other, to step both
of its perceivers; who goes first rotates per keyframe (worker and perceiver), and only one
worker computes at a time, so both versions see the same machine load.

The baseline loads this checkout's weights with the config of its own shipped model of the same
task (the architectures must agree: the script compares the two configs' model sections on the
keys both know and stops where they differ; the baseline's loader checks every tensor name and
shape). Medians over keyframes 1-20 and 180-200 (1-based) and over all keyframes, per version
and perceiver; the baseline / current speed-up of each perceiver; each version's online /
single-view ratio, as the median of the per-keyframe ratios and as the ratio of window medians:

    .venv/bin/python benchmarks/bench_commits.py --baseline 8867bee
    # -> benchmarks/results/bench_commits.json, a table on stdout

8867bee is the last commit before issue 25's first speed change. Timings are this machine's at
the time: compare within one run.
"""

from __future__ import annotations

import argparse
import itertools
import json
import shutil
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))

from online3d.eval.provenance import provenance  # noqa: E402
from online3d.fileio import atomic_write_json  # noqa: E402
from online3d.shipped import shipped_path  # noqa: E402

STREAM_SEED = 3
WINDOWS = {"1-20": (1, 20), "180-200": (180, 200)}
KINDS = ("sv", "online")

# The worker uses only the public API that both versions have: Frame, from_checkpoint, step.
WORKER = r"""
import json, sys, time
import numpy as np
import torch
sys.path.insert(0, sys.argv[1])
from online3d.data.frame import Frame
from online3d.perceiver import OnlinePerceiver
sem, det, points, threads = sys.argv[2], sys.argv[3], int(sys.argv[4]), int(sys.argv[5])
torch.set_num_threads(threads)
perceivers = {kind: OnlinePerceiver.from_checkpoint(sem, num_points=points, detector=det,
                                                    single_view=kind == "sv")
              for kind in ("sv", "online")}
print(json.dumps({"ready": True}), flush=True)
for line in sys.stdin:
    path, order = line.split()
    with np.load(path) as z:
        frame = Frame(rgb=z["rgb"], depth=z["depth"], K=z["K"], T_wc=z["T_wc"],
                      index=int(z["index"]), source="bench_commits")
    out = {}
    for kind in order.split(","):
        t0 = time.perf_counter()
        state = perceivers[kind].step(frame)
        out[kind] = None if state.skipped else time.perf_counter() - t0
    print(json.dumps(out), flush=True)
"""

SHIPPED_OF = r"""
import sys
sys.path.insert(0, sys.argv[1])
from online3d.shipped import shipped_path
print(shipped_path("semantic")); print(shipped_path("detection"))
"""


def _write_stream(args: argparse.Namespace, folder: Path) -> tuple[list[Path], str]:
    """Write the keyframes as ``.npz`` files; the paths and a description of the source."""
    if args.input:
        from online3d.data.readers import open_sequence

        kwargs = {"keyframe_interval": args.every} if args.every > 1 else {}
        frames, source = open_sequence(args.input, **kwargs), args.input
    else:
        from online3d.data.synth.generate import SynthConfig, SynthScene

        scene = SynthScene.sample(STREAM_SEED, 0, SynthConfig(frames=args.keyframes,
                                                              speed=(0.05, 0.2)))  # fmt: skip
        frames = scene.frames()
        source = f"SynthRooms seed {STREAM_SEED} scene 0, {args.keyframes} keyframes"
    paths = []
    for i, f in enumerate(itertools.islice(frames, args.keyframes)):
        p = folder / f"{i:05d}.npz"
        np.savez(p, rgb=f.rgb, depth=f.depth, K=f.K, T_wc=f.T_wc, index=f.index)
        paths.append(p)
    return paths, source


def _known_keys_differ(a: Any, b: Any, where: str = "") -> list[str]:
    """Paths where ``a`` (the baseline's config) and ``b`` disagree on keys both have."""
    if isinstance(a, dict) and isinstance(b, dict):
        out = []
        for k in a.keys() & b.keys():
            out += _known_keys_differ(a[k], b[k], f"{where}.{k}")
        return out
    return [] if a == b else [where]


def _baseline_run(weights: Path, baseline_cfg: Path, folder: Path) -> Path:
    """A run folder of ``weights`` with the baseline's config of the same architecture."""
    ours = json.loads((weights / "config.json").read_text())
    theirs = json.loads(baseline_cfg.read_text())
    for key in ("model", "detector"):
        bad = _known_keys_differ(theirs.get(key), ours.get(key), key)
        if bad:
            raise SystemExit(f"{weights} and the baseline's {baseline_cfg} differ in "
                             f"{bad}: the baseline cannot load these weights as the same "
                             "model")  # fmt: skip
    folder.mkdir(parents=True)
    shutil.copy(weights / "model.safetensors", folder / "model.safetensors")
    shutil.copy(baseline_cfg, folder / "config.json")
    return folder


class Worker:
    """One version's worker process (see ``WORKER``)."""

    def __init__(self, src: Path, sem: Path, det: Path, points: int, threads: int,
                 script: Path) -> None:  # fmt: skip
        self.proc = subprocess.Popen(
            [sys.executable, str(script), str(src), str(sem), str(det), str(points), str(threads)],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
        )  # fmt: skip
        self._read()

    def _read(self) -> dict:
        line = self.proc.stdout.readline() if self.proc.stdout else ""
        if not line:
            raise SystemExit(f"a worker stopped (exit {self.proc.wait()}); its error is above")
        return json.loads(line)

    def step(self, path: Path, order: tuple[str, ...]) -> dict:
        assert self.proc.stdin is not None
        self.proc.stdin.write(f"{path} {','.join(order)}\n")
        self.proc.stdin.flush()
        return self._read()

    def close(self) -> None:
        if self.proc.stdin:
            self.proc.stdin.close()
        self.proc.wait(timeout=60)


def _median(vals: list[float | None], lo: int, hi: int) -> float:
    return statistics.median(v for v in vals[lo - 1 : hi] if v is not None)


def summarise(steps: dict[str, dict[str, list[float | None]]]) -> dict[str, Any]:
    """Window medians, speed-ups and online / single-view ratios from per-keyframe seconds.

    Args:
        steps: ``steps[version][kind]``: seconds per keyframe (None where the step skipped).
    """
    n = min(len(v) for d in steps.values() for v in d.values())
    windows = {w: (lo, min(hi, n)) for w, (lo, hi) in WINDOWS.items() if lo <= n}
    windows["all"] = (1, n)
    out: dict[str, Any] = {"windows": {}}
    for w, (lo, hi) in windows.items():
        med = {ver: {k: _median(v, lo, hi) for k, v in d.items()} for ver, d in steps.items()}
        entry: dict[str, Any] = {"median_s": med, "online_over_sv": {}}
        for ver, d in steps.items():
            pairs = zip(d["online"][lo - 1 : hi], d["sv"][lo - 1 : hi], strict=True)
            per = [o / s for o, s in pairs if o is not None and s is not None]
            entry["online_over_sv"][ver] = {
                "per_keyframe_median": statistics.median(per),
                "window_medians": med[ver]["online"] / med[ver]["sv"],
            }  # fmt: skip
        if {"baseline", "current"} <= steps.keys():
            entry["speedup"] = {k: med["baseline"][k] / med["current"][k] for k in KINDS}
        out["windows"][w] = entry
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--baseline", default="8867bee", help="commit whose code is the baseline")
    ap.add_argument("--semantic", type=Path, default=shipped_path("semantic"))
    ap.add_argument("--detector", type=Path, default=shipped_path("detection"))
    ap.add_argument("--input", default=None, help="a sequence (default: a generated stream)")
    ap.add_argument("--every", type=int, default=1, help="--input's keyframe interval")
    ap.add_argument("--keyframes", type=int, default=200)
    ap.add_argument("--points", type=int, default=20000)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks/results/bench_commits.json")
    args = ap.parse_args()
    work = Path(tempfile.mkdtemp(prefix="online3d-commits-"))
    tree = work / "baseline"
    subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", "--quiet", str(tree),
                    args.baseline], check=True)  # fmt: skip
    workers: dict[str, Worker] = {}
    try:
        (work / "stream").mkdir()
        paths, source = _write_stream(args, work / "stream")
        shipped = subprocess.run(
            [sys.executable, "-c", SHIPPED_OF, str(tree / "src")],
            capture_output=True, text=True, check=True,
        ).stdout.split()  # fmt: skip
        base_sem = _baseline_run(args.semantic, Path(shipped[0]) / "config.json", work / "b_sem")
        base_det = _baseline_run(args.detector, Path(shipped[1]) / "config.json", work / "b_det")
        script = work / "worker.py"
        script.write_text(WORKER)
        workers = {
            "baseline": Worker(tree / "src", base_sem, base_det, args.points, args.threads, script),
            "current": Worker(ROOT / "src", args.semantic, args.detector, args.points,
                              args.threads, script),
        }  # fmt: skip
        steps = {ver: {k: [] for k in KINDS} for ver in workers}
        for i, path in enumerate(paths):
            vers = list(workers) if i % 2 == 0 else list(workers)[::-1]
            order = KINDS if (i // 2) % 2 == 0 else KINDS[::-1]
            for ver in vers:
                for k, v in workers[ver].step(path, order).items():
                    steps[ver][k].append(v)
            if i % 20 == 19:
                print(f"keyframe {i + 1}: " + ", ".join(
                    f"{ver} sv {1000 * steps[ver]['sv'][-1]:.0f} / online "
                    f"{1000 * steps[ver]['online'][-1]:.0f} ms" for ver in workers), flush=True)
    finally:
        for w in workers.values():
            w.close()
        subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(tree)],
                       check=False)  # fmt: skip
        shutil.rmtree(work, ignore_errors=True)
    result: dict[str, Any] = {
        "benchmark": "bench_commits", "source": source, "points": args.points,
        "threads": args.threads, "keyframes": len(paths),
        "baseline_commit": subprocess.run(["git", "-C", str(ROOT), "rev-parse", args.baseline],
                                          capture_output=True, text=True,
                                          check=True).stdout.strip(),
        **summarise(steps),
        "steps_ms": {ver: {k: [None if s is None else round(1000 * s, 2) for s in v]
                           for k, v in d.items()} for ver, d in steps.items()},
        "provenance": provenance([args.semantic, args.detector], None, command=sys.argv),
    }  # fmt: skip
    print(f"\n{'window':>8} {'perceiver':>9} {'baseline':>9} {'current':>9} {'speed-up':>8}")
    for w, e in result["windows"].items():
        for k in KINDS:
            b, c = e["median_s"]["baseline"][k], e["median_s"]["current"][k]
            print(f"{w:>8} {k:>9} {1000 * b:7.0f}ms {1000 * c:7.0f}ms {b / c:7.2f}x")
        for ver, r in e["online_over_sv"].items():
            print(f"{w:>8} online / sv, {ver}: per keyframe {r['per_keyframe_median']:.2f}, "
                  f"window medians {r['window_medians']:.2f}")
    atomic_write_json(args.out, result, indent=1)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
