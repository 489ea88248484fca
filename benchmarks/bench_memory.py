"""Flat cost on a long stream: step latency, voxel counts and process memory over 5000 frames.

Streams a long SynthRooms scan (the camera walks the room's loop again and again, rendered on
the fly) through the online segmenter, and records every ``--every`` frames the voxel count of
each point-memory level, the fused-scene size and the process's resident memory, and at the
``--at`` frames (default 100 / 1000 / 5000) the median step latency of the ``--window`` steps
ending there. The per-step cost must not grow with the fused scene (goal: the latency at frame
5000 within 10 % of frame 100); the point memory must stay at or under N_max; with
``--max-scene-voxels`` the fused map is bounded too (the voxels farthest from the camera go).

    .venv/bin/python benchmarks/bench_memory.py [--frames 5000] [--run RUN]
        [--max-voxels N] [--max-scene-voxels M] [--out FILE]

Prints a table, writes benchmarks/results/bench_memory.json (with provenance).
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import torch
from tqdm import tqdm

from online3d.data.preprocess import PreprocessConfig
from online3d.data.synth.generate import SynthConfig, SynthScene
from online3d.eval.provenance import provenance
from online3d.factory.runs import load_segmenter
from online3d.fileio import atomic_write_json
from online3d.perceiver import OnlinePerceiver
from online3d.shipped import shipped_path

ROOT = Path(__file__).resolve().parents[1]
SHIPPED = shipped_path("semantic")
SCENE = (4, 0)  # SynthRooms seed and index of the streamed room


def rss_mib() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=5000)
    ap.add_argument("--run", default=str(SHIPPED), help="online run folder (default: shipped)")
    ap.add_argument("--max-voxels", type=int, default=None, help="override N_max per level")
    ap.add_argument("--max-scene-voxels", type=int, default=None, help="bound the fused map")
    ap.add_argument("--points", type=int, default=10000)
    ap.add_argument("--every", type=int, default=250)
    ap.add_argument("--at", default="100,1000,5000", help="frames to report latency at")
    ap.add_argument("--window", type=int, default=50, help="steps per latency median")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out", default=str(ROOT / "benchmarks/results/bench_memory.json"))
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    at = sorted({int(x) for x in args.at.split(",") if int(x) <= args.frames})
    model = load_segmenter(args.run)[0]
    if args.max_voxels:  # the bound is a run-time setting of each adapter's memory
        for adapter in model.adapters.point.values():
            adapter.max_voxels = args.max_voxels
    n_max = {int(k): a.max_voxels for k, a in model.adapters.point.items()}
    perceiver = OnlinePerceiver(
        model, PreprocessConfig(num_points=args.points), max_scene_voxels=args.max_scene_voxels
    )
    # one loop of the room per ~100 frames; the scene is revisited again and again
    scene = SynthScene.sample(*SCENE, SynthConfig(frames=args.frames, speed=(0.001, 0.2)))
    rows, latency, lat_rows = [], [], []
    t0 = time.perf_counter()
    bar = tqdm(scene.frames(), total=args.frames, unit="frame", mininterval=5)
    for i, frame in enumerate(bar, start=1):
        latency.append(perceiver.step(frame).latency_ms)
        if i in at:
            win = latency[-args.window :]
            lat_rows.append({
                "frame": i, "median_ms": statistics.median(win),
                "p90_ms": sorted(win)[int(0.9 * (len(win) - 1))], "window": len(win),
                "fused_voxels": len(perceiver.fusion), "rss_mib": rss_mib(),
            })  # fmt: skip
        if i % args.every == 0 or i == args.frames or i in at:
            row = {
                "frame": i,
                "memory_voxels": {str(k): len(m) for k, m in perceiver.state.point_memory.items()},
                "fused_voxels": len(perceiver.fusion),
                "rss_mib": rss_mib(),
                "seconds": time.perf_counter() - t0,
            }
            rows.append(row)
            mem = " ".join(f"{v:>7}" for v in row["memory_voxels"].values())
            bar.write(
                f"{i:>6} frames  memory {mem}  fused {row['fused_voxels']:>8}  "
                f"rss {row['rss_mib']:8.1f} MiB  step {statistics.median(latency[-50:]):6.1f} ms"
            )
    bounded = all(row["memory_voxels"][str(k)] <= n for row in rows for k, n in n_max.items())
    half = rows[len(rows) // 2]
    growth = rows[-1]["rss_mib"] - half["rss_mib"]
    first = lat_rows[0]["median_ms"]
    print(f"\nstep latency (median of the {args.window} steps ending at each frame):")
    print(f"{'frame':>6} {'median':>9} {'p90':>9} {'/ first':>8} {'fused voxels':>13} {'RSS':>9}")
    for r in lat_rows:
        r["ratio_to_first"] = r["median_ms"] / first
        print(f"{r['frame']:>6} {r['median_ms']:7.1f}ms {r['p90_ms']:7.1f}ms "
              f"{r['ratio_to_first']:8.2f} {r['fused_voxels']:>13,} "
              f"{r['rss_mib']:6.0f}MiB")  # fmt: skip
    print(f"N_max per level {n_max}: bounded = {bounded}; RSS growth over the second half "
          f"{growth:+.1f} MiB")  # fmt: skip
    atomic_write_json(args.out, {
        "benchmark": "memory", "frames": args.frames, "points": args.points, "n_max": n_max,
        "max_scene_voxels": args.max_scene_voxels, "bounded": bounded,
        "rss_growth_second_half_mib": growth, "latency": lat_rows, "rows": rows,
        "scene": scene.name,
        "provenance": provenance(
            [args.run], None, data_seeds={"synth_seed": SCENE[0], "synth_index": SCENE[1]}
        ),
    })  # fmt: skip
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
