"""Two or more segmenters side by side on a real RGB-D stream that has no labels (default: the
repository's real fixture): one picture with a panel per model, and per model the share of the
fused scene's voxels given each class, so that "walls called bookshelf" is a number.

    .venv/bin/python benchmarks/real_fixture_compare.py \\
        --model "control=runs/semseg_synth_sv_kinect_ft" \\
        --model "mixed=runs/semseg_synth_sv_mixed" \\
        --out benchmarks/results/real_fixture_sensor     # -> .png (scene views) and .json

The stream is read as ``online3d run`` reads it (``--gravity on`` aligns the world z-up from
its first frames); each model runs single-view unless its run has adapters.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))

from online3d.data.classes import SCANNET20  # noqa: E402
from online3d.data.readers import open_sequence  # noqa: E402
from online3d.demo import run_perception  # noqa: E402
from online3d.eval.provenance import git_info, sha256_file  # noqa: E402
from online3d.perceiver import OnlinePerceiver  # noqa: E402
from online3d.train.checkpoint import WEIGHTS_NAME  # noqa: E402


def class_shares(labels: np.ndarray) -> dict[str, float]:
    """Fraction of the labelled voxels per SCANNET20 class (classes with none left out)."""
    labels = labels[labels >= 0]
    counts = np.bincount(labels, minlength=len(SCANNET20))
    total = max(int(counts.sum()), 1)
    return {SCANNET20[i]: round(float(c) / total, 4) for i, c in enumerate(counts) if c}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--model", action="append", required=True, metavar="NAME=RUN",
                    help="a segmenter run folder, shown as NAME")  # fmt: skip
    ap.add_argument("--input", default=str(ROOT / "tests/fixtures/slambook_dining"))
    ap.add_argument("--gravity", choices=("auto", "on", "off"), default="on")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks/results/real_fixture_compare")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    specs = [m.split("=", 1) for m in args.model]
    if any(len(s) != 2 for s in specs):
        raise SystemExit("--model takes NAME=RUN")
    perceivers = {name: OnlinePerceiver.from_checkpoint(run) for name, run in specs}
    reader = open_sequence(args.input, gravity=args.gravity)
    tmp = args.out.parent / (args.out.name + "_views")
    summary = run_perception(perceivers, reader, tmp, reader.name, progress=False)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    (tmp / "scene.png").replace(args.out.with_suffix(".png"))
    for f in ("stream.rrd", "summary.json"):
        (tmp / f).unlink(missing_ok=True)
    tmp.rmdir()
    record = {
        "what": "class shares of the fused scene's voxels per model on an unlabelled stream",
        "input": str(Path(args.input).relative_to(ROOT))
        if Path(args.input).is_relative_to(ROOT)
        else args.input,
        "frames": summary["frames"],
        "gravity": args.gravity,
        "models": {
            name: {
                "run": run,
                "weights_sha256": sha256_file(Path(run) / WEIGHTS_NAME),
                "median_latency_ms": round(summary["methods"][name]["median_latency_ms"], 1),
                "class_shares": class_shares(perceivers[name].scene().labels),
            }
            for name, run in specs
        },
        "command": " ".join([Path(sys.argv[0]).name, *sys.argv[1:]]),
        "git": git_info(ROOT),
    }
    args.out.with_suffix(".json").write_text(json.dumps(record, indent=1) + "\n")
    for name, m in record["models"].items():
        top = sorted(m["class_shares"].items(), key=lambda kv: -kv[1])[:6]
        print(f"{name:10s} " + ", ".join(f"{k} {100 * v:.1f} %" for k, v in top))
    print(f"wrote {args.out.with_suffix('.png')} and .json")
    return 0


if __name__ == "__main__":
    sys.exit(main())
