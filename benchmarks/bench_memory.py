"""Bounded memory on a long stream: voxel counts and process memory over 2000 frames.

Streams a long SynthRooms scan (the camera walks the room's loop again and again, rendered on
the fly) through the online segmenter with the shipped config's memory bound, and records
every 100 frames the voxel count of each point-memory level, the fused-scene size and the
process's resident memory. The point memory must stay at or under N_max and the resident
memory must stop growing once the room is covered (the fused map grows with the observed
area only).

    .venv/bin/python benchmarks/bench_memory.py [--frames 2000] [--run RUN]

Prints a table, writes benchmarks/results/bench_memory.json.
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path

import torch

from online3d.config import load_experiment, replace
from online3d.data.preprocess import PreprocessConfig
from online3d.data.synth.generate import SynthConfig, SynthScene
from online3d.eval.evaluate import load_segmenter
from online3d.models.perception.build import build_segmenter
from online3d.perceiver import OnlinePerceiver

ROOT = Path(__file__).resolve().parents[1]


def rss_mib() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=2000)
    ap.add_argument("--run", help="online run folder (default: the config, untrained)")
    ap.add_argument("--max-voxels", type=int, default=None, help="override N_max")
    ap.add_argument("--points", type=int, default=10000)
    ap.add_argument("--every", type=int, default=100)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out", default=str(ROOT / "benchmarks/results/bench_memory.json"))
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    if args.run:
        model = load_segmenter(args.run)[0]
        if args.max_voxels:  # the bound is a run-time setting of each adapter's memory
            for adapter in model.adapters.point.values():
                adapter.max_voxels = args.max_voxels
    else:
        cfg = load_experiment(ROOT / "configs/semseg_synth_online.json").model
        if args.max_voxels:
            cfg = replace(cfg, adapters=replace(cfg.adapters, max_voxels=args.max_voxels))
        model = build_segmenter(cfg).eval()
    n_max = {int(k): a.max_voxels for k, a in model.adapters.point.items()}
    perceiver = OnlinePerceiver(model, PreprocessConfig(num_points=args.points))
    # one loop of the room per 100 frames; the scene is revisited 20 times in 2000 frames
    scene = SynthScene.sample(4, 0, SynthConfig(frames=args.frames, speed=(0.001, 0.2)))
    rows = []
    t0 = time.perf_counter()
    for i, frame in enumerate(scene.frames(), start=1):
        perceiver.step(frame)
        if i % args.every == 0 or i == args.frames:
            row = {
                "frame": i,
                "memory_voxels": {str(k): len(m) for k, m in perceiver.state.point_memory.items()},
                "fused_voxels": len(perceiver.fusion),
                "rss_mib": rss_mib(),
                "seconds": time.perf_counter() - t0,
            }
            rows.append(row)
            mem = " ".join(f"{v:>7}" for v in row["memory_voxels"].values())
            print(
                f"{i:>6} frames  memory {mem}  fused {row['fused_voxels']:>8}  "
                f"rss {row['rss_mib']:8.1f} MiB  {row['seconds']:7.1f} s",
                flush=True,
            )
    bounded = all(row["memory_voxels"][str(k)] <= n for row in rows for k, n in n_max.items())
    half = rows[len(rows) // 2]
    growth = rows[-1]["rss_mib"] - half["rss_mib"]
    print(f"\nN_max per level {n_max}: bounded = {bounded}; RSS growth over the second half "
          f"{growth:+.1f} MiB")  # fmt: skip
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({
        "benchmark": "memory", "frames": args.frames, "points": args.points, "n_max": n_max,
        "bounded": bounded, "rss_growth_second_half_mib": growth, "rows": rows,
        "scene": scene.name, "machine": platform.platform(),
    }, indent=2))  # fmt: skip
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
