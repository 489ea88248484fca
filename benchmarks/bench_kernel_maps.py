"""Kernel maps built in a few training steps with and without sharing
(``online3d.sparse.cpu_conv.SHARE_KERNEL_MAPS``), and the losses of both.

Each variant trains ``--steps`` steps of ``--config`` in this process (one process, the config's
data, ``init_from`` as the config says or ``--init``), counting every kernel map the sparse
layers build; the losses after each step must agree (maps hold indices only, so sharing
changes no number). Writes the counts, the losses and the run's provenance:

    .venv/bin/python benchmarks/bench_kernel_maps.py \
        --config configs/det_synth_online_adapters_long.json --init runs/det_synth_sv
    # -> benchmarks/results/kernel_maps_training.json
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))

from online3d.config import load_experiment, replace  # noqa: E402
from online3d.eval.provenance import provenance  # noqa: E402
from online3d.fileio import atomic_write_json  # noqa: E402
from online3d.sparse import cpu_conv  # noqa: E402


def run(config: Path, steps: int, init: str | None, share: bool) -> dict:
    """Train ``steps`` steps with sharing on or off; the maps built, the losses, the seconds."""
    cfg = load_experiment(config)
    train = replace(cfg.train, steps=steps, log_every=1, checkpoint_every=10**9,
                    init_from=init or cfg.train.init_from, image_pretrain_steps=0)  # fmt: skip
    cfg = replace(cfg, train=train)
    built = [0]
    new_map = cpu_conv._new_map

    def counted(*args):  # noqa: ANN002, ANN202
        built[0] += 1
        return new_map(*args)

    cpu_conv._new_map, cpu_conv.SHARE_KERNEL_MAPS = counted, share
    cpu_conv.clear_shared_maps()
    out = Path(tempfile.mkdtemp(prefix="online3d-maps-"))
    try:
        if cfg.task == "semseg":
            from online3d.train.semseg import train_semseg as train_fn
        else:
            from online3d.train.detection import train_detection as train_fn
        t0 = time.perf_counter()
        train_fn(cfg, out / "run", progress=False)
        seconds = time.perf_counter() - t0
        rows = [json.loads(line) for line in (out / "run/log.jsonl").read_text().splitlines()
                if line.strip()]  # fmt: skip
    finally:
        cpu_conv._new_map, cpu_conv.SHARE_KERNEL_MAPS = new_map, True
        shutil.rmtree(out, ignore_errors=True)
    losses = [r["loss"] for r in rows if r.get("phase") == "main" and "loss" in r]
    return {"share": share, "maps_built": built[0], "losses": losses, "seconds": seconds}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", type=Path, required=True)
    ap.add_argument("--init", default=None, help="weights to start from (default: the config's)")
    ap.add_argument("--steps", type=int, default=8)
    ap.add_argument("--out", type=Path,
                    default=ROOT / "benchmarks/results/kernel_maps_training.json")
    args = ap.parse_args()
    rows = [run(args.config, args.steps, args.init, share) for share in (False, True)]
    same = rows[0]["losses"] == rows[1]["losses"]
    for r in rows:
        print(f"sharing {'on ' if r['share'] else 'off'}: {r['maps_built']} maps built in "
              f"{args.steps} steps, {r['seconds']:.1f} s")  # fmt: skip
    print(f"losses {'identical' if same else 'DIFFER'}: {rows[1]['losses'][-3:]}")
    atomic_write_json(args.out, {
        "benchmark": "bench_kernel_maps", "config": str(args.config), "steps": args.steps,
        "init": args.init, "rows": rows, "losses_identical": same,
        "fewer_maps": 1 - rows[1]["maps_built"] / rows[0]["maps_built"],
        "provenance": provenance([args.init] if args.init else [], None, command=sys.argv),
    })
    return 0 if same else 1


if __name__ == "__main__":
    raise SystemExit(main())
