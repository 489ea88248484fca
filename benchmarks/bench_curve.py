"""Learning curve of a run: the online benchmark's metric against training steps.

Evaluates every snapshot of a run (``train.snapshot_steps`` writes them to
``<run>/snapshots/step_NNNNNN``) and the run's final weights with the online benchmark on the
chosen columns (default: whole streams and sequences of 10 keyframes) at the task's protocol
(``eval.sequences.PROTOCOLS``: detection 5k points, semantics and instances 20k), beside the
single-view model a stage-2 run started from (and any ``--reference`` runs). ``--kind`` says
how the snapshots run: ``online`` (stage 2), ``sv`` (a single-view run, stage 1) or
``offline``. Each point also carries the training loss: the mean of the logged losses since
the previous point. Rows already in ``--out`` with the same weights (SHA-256) are not
evaluated again, so a curve grows as a long run goes on.

    # -> benchmarks/results/curve_detection.json
    .venv/bin/python benchmarks/bench_curve.py --task detection --run runs/det_curve \
        --sv runs/det_synth_sv --data data/synth_val12
    .venv/bin/python benchmarks/bench_curve.py --task detection --kind sv \
        --run runs/det_synth_sv_curve --columns "1 seq" --out benchmarks/results/curve_det_sv.json

Writes the JSON (per step: metric per column, training loss, the weights' hash and the row's
provenance) and a PNG beside it (the loss on a second axis).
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
from online3d.eval.instance_benchmark import run_instance_benchmark  # noqa: E402
from online3d.eval.provenance import sha256_file  # noqa: E402
from online3d.eval.sequences import PROTOCOLS  # noqa: E402
from online3d.fileio import atomic_write_json  # noqa: E402
from online3d.train.checkpoint import WEIGHTS_NAME, load_config, load_train_state  # noqa: E402
from online3d.viz.plots import plot_learning_curve  # noqa: E402

METRICS = {"semseg": ("mIoU",), "detection": ("mAP@0.25", "mAP@0.5"),
           "instance": ("AP@0.25", "AP@0.5")}  # fmt: skip
RUNNERS = {"semseg": run_benchmark, "detection": run_detection_benchmark,
           "instance": run_instance_benchmark}  # fmt: skip


def snapshots(run: Path) -> dict[int, Path]:
    """Step -> run folder: every snapshot and the final weights (at ``train.steps``)."""
    out = {int(p.name.split("_")[1]): p for p in sorted((run / "snapshots").glob("step_*"))}
    if (run / WEIGHTS_NAME).is_file():
        state = load_train_state(run)
        if state is None or "main" in state.get("phases_done", []):
            out.setdefault(load_config(run).train.steps, run)
    return dict(sorted(out.items()))


def training_loss(run: Path, steps: list[int]) -> dict[int, float | None]:
    """Step -> mean logged training loss (``<run>/log.jsonl``, main phase) over the steps
    after the previous entry of ``steps`` up to this one (None where nothing was logged)."""
    log = run / "log.jsonl"
    entries = []
    if log.is_file():
        for line in log.read_text().splitlines():
            try:
                e = json.loads(line)
            except json.JSONDecodeError:  # a line cut by an interrupted run
                continue
            if e.get("phase", "main") == "main" and "loss" in e and "step" in e:
                entries.append((int(e["step"]), float(e["loss"])))
    out, prev = {}, 0
    for step in sorted(steps):
        window = [loss for s, loss in entries if prev < s <= step]
        out[step] = sum(window) / len(window) if window else None
        prev = step
    return out


def evaluate(task: str, methods: list[Method], data: Path, points: int, columns: list[str],
             threads: int) -> dict:  # fmt: skip
    torch.set_num_threads(threads)
    pre = PreprocessConfig(num_points=points)
    return json_safe(RUNNERS[task](methods, data, pre, columns=columns, progress=True))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--task", choices=list(METRICS), required=True)
    ap.add_argument("--run", type=Path, required=True,
                    help="the run folder whose snapshots to score")  # fmt: skip
    ap.add_argument("--kind", choices=["online", "sv", "offline"], default="online",
                    help="how the snapshots run (default online: a stage-2 run)")  # fmt: skip
    ap.add_argument(
        "--sv",
        type=Path,
        default=None,
        help="the single-view run a stage-2 run started from (a dashed line)",
    )
    ap.add_argument(
        "--reference", action="append", default=[], metavar="NAME=RUN[:KIND]",
        help="a run drawn as a dashed line beside the curve (repeat; KIND online, sv or "
        "offline, default online)",
    )  # fmt: skip
    ap.add_argument("--data", type=Path, default=ROOT / "data/synth_val12")
    ap.add_argument("--columns", nargs="+", default=["1 seq", "len 10"])
    ap.add_argument(
        "--points", type=int, default=None, help="points per frame (default: the task's protocol)"
    )
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    points_per_frame = args.points or PROTOCOLS[args.task].num_points
    out = args.out or ROOT / f"benchmarks/results/curve_{args.task}.json"
    old = json.loads(out.read_text()) if out.is_file() else None
    protocol = {"task": args.task, "data": str(args.data), "points": points_per_frame,
                "columns": args.columns, "run": str(args.run)}  # fmt: skip
    if args.kind != "online":
        protocol["kind"] = args.kind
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
            todo.append((f"step {step}", step, folder, digest, args.kind))
    if not done and not todo:
        raise SystemExit(f"{args.run}: no snapshots and no finished weights to score yet")
    wanted = {"single-view": (args.sv, "sv")} if args.sv is not None else {}
    for spec in args.reference:
        name, sep, run = spec.partition("=")
        run, _, kind = run.partition(":")
        kind = kind or "online"
        if not sep or not name or not run or kind not in ("online", "sv", "offline"):
            raise SystemExit(f"--reference {spec!r}: expected NAME=RUN or NAME=RUN:KIND "
                             "(KIND online, sv or offline)")  # fmt: skip
        wanted[name] = (Path(run), kind)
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
        res = evaluate(args.task, methods, args.data, points_per_frame, args.columns, args.threads)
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
    losses = training_loss(args.run, [p["step"] for p in points])
    for p in points:
        p["train_loss"] = losses[p["step"]]
    metric = METRICS[args.task][0]
    print(f"{'':>24s} " + " ".join(f"{c:>9s}" for c in args.columns)
          + f" {'loss':>7s}   ({metric}, %)")  # fmt: skip
    rows = [(n, b) for n, b in baselines.items()] + [(f"step {p['step']}", p) for p in points]
    for name, row in rows:
        loss = row.get("train_loss")
        print(f"{name[:24]:>24s} " + " ".join(f"{100 * row['metrics'][metric][c]:9.1f}"
                                              for c in args.columns)
              + (f" {loss:7.3f}" if loss is not None else f" {'':>7s}"))  # fmt: skip
    atomic_write_json(out, {"benchmark": "learning_curve", "protocol": protocol,
                            "baselines": baselines, "points": points})  # fmt: skip
    plot_learning_curve(
        {
            "steps": [p["step"] for p in points],
            "rows": {c: [100 * p["metrics"][metric][c] for p in points] for c in args.columns},
            "metric": f"{metric} (%)",
            "baselines": {n: {c: 100 * b["metrics"][metric][c] for c in args.columns}
                          for n, b in baselines.items()},
            "train_loss": [p["train_loss"] for p in points],
            "xlabel": "stage-2 steps" if args.kind == "online" else "training steps",
        },
        out.with_suffix(".png"),
        title=f"{args.task}: {args.run.name} on {args.data.name}",
    )  # fmt: skip
    print(f"wrote {out} and {out.with_suffix('.png')}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
