"""Benchmark: SynthRooms generation speed (one scene, 300 frames at 320x240, all files).

Usage: ``.venv/bin/python benchmarks/bench_synth.py [--frames 300] [--scene 0]``. Prints a
small table and writes ``benchmarks/results/bench_synth.json`` (atomically, with provenance).
Target: at most 60 s.
"""

from __future__ import annotations

import argparse
import platform
import tempfile
import time
from dataclasses import asdict
from pathlib import Path

from online3d.data.synth.generate import SynthConfig, SynthScene, write_scene
from online3d.eval.provenance import provenance
from online3d.fileio import atomic_write_json

TARGET_S = 60.0
SYNTH_SEED = 0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--scene", type=int, default=0, help="scene index (seed 0)")
    ap.add_argument("--out", default=str(Path(__file__).parent / "results" / "bench_synth.json"))
    args = ap.parse_args()
    config = SynthConfig(frames=args.frames)
    t0 = time.perf_counter()
    scene = SynthScene.sample(SYNTH_SEED, args.scene, config)
    t_layout = time.perf_counter() - t0
    with tempfile.TemporaryDirectory() as tmp:
        t1 = time.perf_counter()
        write_scene(scene, Path(tmp), preview=False, progress=False)
        t_write = time.perf_counter() - t1
        size = sum(p.stat().st_size for p in Path(tmp).rglob("*") if p.is_file())
    total = t_layout + t_write
    res = {
        "benchmark": "synth",
        "scene": scene.name,
        "room_type": scene.room_type,
        "frames": args.frames,
        "width": config.width,
        "height": config.height,
        "primitives": len(scene.prims),
        "scene_points": int(len(scene.cloud["points"])),
        "seconds": round(total, 3),
        "s_per_frame": round(total / args.frames, 4),
        "layout_s": round(t_layout, 3),
        "target_s": TARGET_S,
        "pass": bool(total <= TARGET_S * args.frames / 300),
        "bytes": size,
        "machine": platform.platform(),
        "python": platform.python_version(),
    }
    print(f"{'frames':>8} {'seconds':>9} {'s/frame':>9} {'target':>8} {'result':>7}")
    print(
        f"{args.frames:>8d} {total:>9.2f} {total / args.frames:>9.4f} {TARGET_S:>8.0f} "
        f"{'pass' if res['pass'] else 'FAIL':>7}"
    )
    print(
        f"scene {scene.name} ({scene.room_type}, {len(scene.prims)} primitives, "
        f"{res['scene_points']} scene points, {size / 1e6:.1f} MB)"
    )
    res["provenance"] = provenance(
        [],
        None,
        data_seeds={
            "generator": "synthrooms",
            "seed": SYNTH_SEED,
            "scenes": {scene.name: {"seed": SYNTH_SEED, "index": args.scene}},
            "config": {
                k: list(v) if isinstance(v, tuple) else v for k, v in asdict(config).items()
            },
        },
    )
    atomic_write_json(args.out, res, indent=1)
    return 0 if res["pass"] else 1


if __name__ == "__main__":
    raise SystemExit(main())
