"""Training speed: the code of a baseline commit against the working tree, in one run.

For each config (stage 2: the semantic and detection adapter recipes, by default; with
``--stage1`` the single-view recipes ``semseg_synth_sv`` and ``det_synth_sv``, their 2D
pre-training phase left out, so the main phase is what is timed; with ``--stage0`` the
offline, point-only recipes ``semseg_synth_offline`` and ``det_synth_offline``) it
trains a few steps with the baseline commit's code (checked out into a temporary git
worktree), with this checkout's code in one process, and with this checkout's code under
``torchrun`` in ``--procs`` processes that share the same threads (each takes its share of
the batch; :mod:`online3d.train.distributed`), one after the other in each of ``--rounds``
rounds so that all see the same machine load. Each run is a fresh process that starts from
the same single-view run and reads the same clips (steps are seeded by their index); the
first ``--warmup`` steps are not timed. Timing comes from the run's own ``log.jsonl``
(``log_every = 1``: cumulative steps per second after each step), which both versions write.

    .venv/bin/python benchmarks/bench_stage2.py --baseline a3d3ad8
    # -> benchmarks/results/bench_stage2.json, a table on stdout
    .venv/bin/python benchmarks/bench_stage2.py --baseline 8867bee --stage1 \
        --out benchmarks/results/speed_issue25/train_stage1_8867bee.json
    .venv/bin/python benchmarks/bench_stage2.py --baseline 8867bee --stage0 \
        --out benchmarks/results/speed_issue25/train_stage0_8867bee.json

Needs ``data/synth_train`` and, for stage 2, the single-view runs ``runs/{semseg,det}_synth_sv``
(``online3d export <shipped online run> runs/semseg_synth_sv --single-view --full-precision``
gives one of the shipped architecture).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))

from online3d.eval.provenance import provenance  # noqa: E402
from online3d.fileio import atomic_write_json  # noqa: E402

CONFIGS = (
    "configs/semseg_synth_online_adapters.json",
    "configs/det_synth_online_adapters_long.json",
)
STAGE1_CONFIGS = ("configs/semseg_synth_sv.json", "configs/det_synth_sv.json")
STAGE0_CONFIGS = ("configs/semseg_synth_offline.json", "configs/det_synth_offline.json")

RUNNER = r"""
import sys
from pathlib import Path
sys.path.insert(0, sys.argv[1])
from online3d.config import load_experiment, replace
cfg = load_experiment(sys.argv[2])
steps, out = int(sys.argv[3]), Path(sys.argv[4])
train = replace(cfg.train, steps=steps, log_every=1, checkpoint_every=10**9,
                init_from=sys.argv[5] or None, image_pretrain_steps=0)
cfg = replace(cfg, train=train, data=replace(cfg.data, train_root=sys.argv[6]))
if cfg.task == "semseg":
    from online3d.train.semseg import train_semseg as train
else:
    from online3d.train.detection import train_detection as train
train(cfg, out, progress=False)
"""


def _timed_steps(log: Path, warmup: int) -> tuple[float, int]:
    """Seconds spent on the steps after ``warmup`` and their count, from ``log.jsonl``."""
    rows = [json.loads(line) for line in log.read_text().splitlines() if line.strip()]
    rows = [r for r in rows if r.get("phase") == "main"]
    elapsed = {int(r["step"]): int(r["step"]) / float(r["it_per_s"]) for r in rows}
    last = max(elapsed)
    if warmup not in elapsed or last <= warmup:
        raise SystemExit(f"{log}: the log has no step {warmup} or nothing after it")
    return elapsed[last] - elapsed[warmup], last - warmup


def _run_once(src: Path, config: Path, steps: int, init: Path | str, data: Path, work: Path,
              warmup: int, threads: int, procs: int = 1) -> float:  # fmt: skip
    """Steps per second of one run; ``procs`` > 1 runs it under torchrun with that many
    processes sharing the ``threads``."""
    out = work / "run"
    shutil.rmtree(out, ignore_errors=True)
    env = dict(os.environ, OMP_NUM_THREADS=str(max(1, threads // procs)), PYTHONPATH=str(src))
    runner = work / "runner.py"
    runner.write_text(RUNNER)
    launch = [sys.executable, str(runner)]
    if procs > 1:
        launch = [sys.executable, "-m", "torch.distributed.run", "--standalone",
                  f"--nproc_per_node={procs}", str(runner)]  # fmt: skip
    done = subprocess.run(
        [*launch, str(src), str(config), str(steps), str(out), str(init), str(data)],
        capture_output=True, text=True, env=env,
    )  # fmt: skip
    if done.returncode != 0:
        raise SystemExit(f"training with {src} failed:\n{done.stderr[-3000:]}")
    secs, n = _timed_steps(out / "log.jsonl", warmup)
    return n / secs


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--baseline", default="a3d3ad8", help="commit whose code is the baseline")
    ap.add_argument("--configs", nargs="+", default=None,
                    help="configs to time (default: the stage-2 recipes, or --stage1's / "
                         "--stage0's)")  # fmt: skip
    stage = ap.add_mutually_exclusive_group()
    stage.add_argument("--stage1", action="store_true", help="the single-view recipes")
    stage.add_argument("--stage0", action="store_true", help="the offline (point-only) recipes")
    ap.add_argument("--steps", type=int, default=8, help="timed steps per run")
    ap.add_argument("--warmup", type=int, default=2, help="untimed first steps per run")
    ap.add_argument("--rounds", type=int, default=3, help="baseline / current pairs per config")
    ap.add_argument("--threads", type=int, default=2, help="threads of a run (all processes)")
    ap.add_argument("--procs", type=int, default=2, help="processes of the torchrun variant")
    ap.add_argument("--data", type=Path, default=ROOT / "data/synth_train")
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks/results/bench_stage2.json")
    args = ap.parse_args()
    if args.configs is None:
        args.configs = list(STAGE1_CONFIGS if args.stage1
                            else STAGE0_CONFIGS if args.stage0 else CONFIGS)  # fmt: skip
    work = Path(tempfile.mkdtemp(prefix="online3d-stage2-"))
    base_tree = work / "baseline"
    subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", "--quiet",
                    str(base_tree), args.baseline], check=True)  # fmt: skip
    rows = []
    try:
        for cfg_rel in args.configs:
            cfg_path = ROOT / cfg_rel
            init_from = json.loads(cfg_path.read_text())["train"].get("init_from")
            init = "" if init_from is None else ROOT / init_from
            variants = {
                "baseline": (base_tree / "src", base_tree / cfg_rel, 1),
                "current": (ROOT / "src", cfg_path, 1),
                f"current, {args.procs} processes": (ROOT / "src", cfg_path, args.procs),
            }
            rates: dict[str, list[float]] = {k: [] for k in variants}
            for r in range(args.rounds):
                for name, (src, cfg, procs) in variants.items():
                    rate = _run_once(src, cfg, args.warmup + args.steps, init, args.data, work,
                                     args.warmup, args.threads, procs)  # fmt: skip
                    rates[name].append(rate)
                    print(f"{Path(cfg_rel).stem} round {r + 1} {name}: {rate:.3f} steps/s",
                          flush=True)  # fmt: skip
            row: dict = {"config": cfg_rel, "steps_per_s": rates, "speedup": {}}
            for name in list(variants)[1:]:
                ratios = [c / b for b, c in zip(rates["baseline"], rates[name], strict=True)]
                row["speedup"][name] = {
                    "per_round": ratios, "median": statistics.median(ratios),
                    "min": min(ratios), "max": max(ratios),
                }  # fmt: skip
            rows.append(row)
    finally:
        subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(base_tree)],
                       check=False)  # fmt: skip
        shutil.rmtree(work, ignore_errors=True)
    print(f"\n{'config':44s} {'variant':22s} {'steps/s':>8s} {'speed-up (range)':>18s}")
    for row in rows:
        for name, rates in row["steps_per_s"].items():
            sp = row["speedup"].get(name)
            ratio = "" if sp is None else f"{sp['median']:.2f}x ({sp['min']:.2f}-{sp['max']:.2f})"
            print(f"{row['config']:44s} {name:22s} {statistics.median(rates):8.3f} {ratio:>18s}")
    atomic_write_json(args.out, {
        "benchmark": "training_speed",
        "baseline_commit": subprocess.run(
            ["git", "-C", str(ROOT), "rev-parse", args.baseline], capture_output=True,
            text=True, check=True).stdout.strip(),
        "steps": args.steps, "warmup": args.warmup, "rounds": args.rounds,
        "threads": args.threads, "procs": args.procs, "rows": rows,
        "provenance": provenance([], args.data, command=sys.argv),
    })  # fmt: skip
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
