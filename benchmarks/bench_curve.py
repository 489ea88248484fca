"""Learning curve of a stage-2 run: the online benchmark's metric against training steps.

Evaluates every snapshot of a run (``train.snapshot_steps`` writes them to
``<run>/snapshots/step_NNNNNN``) and the run's final weights with the online benchmark on the
chosen columns (default: whole streams and sequences of 10 keyframes), beside the
single-view model it started from (and any ``--reference`` online runs). Rows already in
``--out`` with the same weights (SHA-256) are not evaluated again, so a curve grows as a long
run goes on.

    .venv/bin/python benchmarks/bench_curve.py --task detection --run runs/det_curve \
        --sv runs/det_synth_sv --data data/synth_val   # -> benchmarks/results/curve_detection.json

Writes the JSON (per step: metric per column, the weights' hash and the row's provenance)
and a PNG beside it.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))

from online3d.data.preprocess import PreprocessConfig  # noqa: E402
from online3d.eval.benchmark import Method, run_benchmark  # noqa: E402
from online3d.eval.detection_benchmark import run_detection_benchmark  # noqa: E402
from online3d.eval.detection_eval import json_safe  # noqa: E402
from online3d.eval.provenance import sha256_file  # noqa: E402
from online3d.fileio import atomic_write_json  # noqa: E402
from online3d.train.checkpoint import WEIGHTS_NAME, load_config, load_train_state  # noqa: E402
from online3d.viz.plots import plot_learning_curve  # noqa: E402

METRICS = {"semseg": ("mIoU",), "detection": ("mAP@0.25", "mAP@0.5")}


def snapshots(run: Path) -> dict[int, Path]:
    """Step -> run folder: every snapshot and the final weights (at ``train.steps``)."""
    out = {int(p.name.split("_")[1]): p for p in sorted((run / "snapshots").glob("step_*"))}
    if (run / WEIGHTS_NAME).is_file():
        state = load_train_state(run)
        if state is None or "main" in state.get("phases_done", []):
            out.setdefault(load_config(run).train.steps, run)
    return dict(sorted(out.items()))


def evaluate(task: str, methods: list[Method], data: Path, points: int, columns: list[str],
             threads: int) -> dict:  # fmt: skip
    torch.set_num_threads(threads)
    pre = PreprocessConfig(num_points=points)
    run = run_detection_benchmark if task == "detection" else run_benchmark
    return json_safe(run(methods, data, pre, columns=columns, progress=True))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--task", choices=list(METRICS), required=True)
    ap.add_argument("--run", type=Path, required=True, help="stage-2 run folder")
    ap.add_argument("--sv", type=Path, required=True, help="the single-view run it started from")
    ap.add_argument(
        "--reference", action="append", default=[], metavar="NAME=RUN",
        help="an online run drawn as a dashed line beside the curve (repeat)",
    )  # fmt: skip
    ap.add_argument("--data", type=Path, default=ROOT / "data/synth_val")
    ap.add_argument("--columns", nargs="+", default=["1 seq", "len 10"])
    ap.add_argument("--points", type=int, default=20000)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    out = args.out or ROOT / f"benchmarks/results/curve_{args.task}.json"
    old = json.loads(out.read_text()) if out.is_file() else None
    protocol = {"task": args.task, "data": str(args.data), "points": args.points,
                "columns": args.columns, "run": str(args.run)}  # fmt: skip
    if old is not None and old.get("protocol") != protocol:
        raise SystemExit(f"{out} holds a curve measured differently ({old.get('protocol')}); "
                         "pass another --out")  # fmt: skip
    done = {r["step"]: r for r in (old or {}).get("points", [])}
    todo, points = [], []
    for step, folder in snapshots(args.run).items():
        digest = sha256_file(folder / WEIGHTS_NAME)
        if step in done and done[step]["weights_sha256"] == digest:
            points.append(done[step])
        else:
            todo.append((f"step {step}", step, folder, digest, "online"))
    wanted = {"single-view": (args.sv, "sv")}
    for spec in args.reference:
        name, sep, run = spec.partition("=")
        if not sep or not name or not run:
            raise SystemExit(f"--reference {spec!r}: expected NAME=RUN")
        wanted[name] = (Path(run), "online")
    baselines: dict = {}
    for name, (run, kind) in wanted.items():
        row = (old or {}).get("baselines", {}).get(name)
        digest = sha256_file(run / WEIGHTS_NAME)
        if row is not None and row["weights_sha256"] == digest and row["run"] == str(run):
            baselines[name] = row
        else:
            todo.append((name, None, run, digest, kind))
    if todo:
        methods = [Method(name, str(folder), kind) for name, _, folder, _, kind in todo]
        res = evaluate(args.task, methods, args.data, args.points, args.columns, args.threads)
        by_name = {m["name"]: m for m in res["methods"]}
        for name, step, folder, digest, _ in todo:
            row = {
                "run": str(folder), "weights_sha256": digest,
                "metrics": {k: {c: res["results"][name][c][k] for c in args.columns}
                            for k in METRICS[args.task]},
                "provenance": by_name[name]["provenance"],
            }  # fmt: skip
            if step is None:
                baselines[name] = row
            else:
                points.append({"step": step, **row})
    points.sort(key=lambda r: r["step"])
    metric = METRICS[args.task][0]
    print(f"{'':>24s} " + " ".join(f"{c:>9s}" for c in args.columns) + f"   ({metric}, %)")
    rows = [(n, b) for n, b in baselines.items()] + [(f"step {p['step']}", p) for p in points]
    for name, row in rows:
        print(f"{name[:24]:>24s} " + " ".join(f"{100 * row['metrics'][metric][c]:9.1f}"
                                              for c in args.columns))  # fmt: skip
    atomic_write_json(out, {"benchmark": "learning_curve", "protocol": protocol,
                            "baselines": baselines, "points": points})  # fmt: skip
    plot_learning_curve(
        {
            "steps": [p["step"] for p in points],
            "rows": {c: [100 * p["metrics"][metric][c] for p in points] for c in args.columns},
            "metric": f"{metric} (%)",
            "baselines": {n: {c: 100 * b["metrics"][metric][c] for c in args.columns}
                          for n, b in baselines.items()},
        },
        out.with_suffix(".png"),
        title=f"{args.task}: {args.run.name} on {args.data.name}",
    )  # fmt: skip
    print(f"wrote {out} and {out.with_suffix('.png')}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
