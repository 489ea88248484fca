"""SynthRooms' sensor profiles side by side: one frame's colour and depth under each, and per
profile the share of pixels without depth and the depth error by distance, over a few frames.

    .venv/bin/python benchmarks/sensor_profiles.py   # -> results/sensor_profiles.{png,json}

Deterministic (scene seed and index fixed); the numbers describe the generator, not a device.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw

from online3d.data.synth.generate import SynthConfig, SynthScene
from online3d.data.synth.preview import colorize_depth
from online3d.data.synth.sensor import SENSOR_PROFILES
from online3d.eval.provenance import git_info

RESULTS = Path(__file__).resolve().parent / "results"
BINS = ((0.5, 1.5), (1.5, 2.5), (2.5, 3.5), (3.5, 4.5))


def profile_stats(scene: SynthScene, frames: list[int]) -> dict[str, object]:
    """Share of hit pixels without depth, and the RMS depth error (mm) per distance bin
    (metres), over ``frames``."""
    missing, errs, zs = [], [], []
    for f in frames:
        v = scene.render(f)
        hit = v.depth_exact > 0
        ok = hit & (v.depth > 0)
        missing.append(float(np.mean(v.depth[hit] == 0)))
        errs.append((v.depth - v.depth_exact)[ok])
        zs.append(v.depth_exact[ok])
    e, z = np.concatenate(errs), np.concatenate(zs)
    rms = {}
    for a, b in BINS:
        m = (z >= a) & (z < b)
        rms[f"{a}-{b} m"] = round(float(np.sqrt(np.mean(e[m] ** 2))) * 1000, 2) if m.any() else None
    return {"missing_depth": round(float(np.mean(missing)), 4), "rms_error_mm": rms}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seed", type=int, default=2)
    ap.add_argument("--index", type=int, default=3)
    ap.add_argument("--frame", type=int, default=20, help="the frame shown")
    ap.add_argument("--out", type=Path, default=RESULTS / "sensor_profiles")
    args = ap.parse_args()
    base = SynthConfig(frames=100, speed=(0.05, 0.2))
    tiles, stats = [], {}
    for name in SENSOR_PROFILES:
        cfg = dataclasses.replace(base, sensor_profile=name)
        scene = SynthScene.sample(args.seed, args.index, cfg)
        v = scene.render(args.frame)
        tiles.append((name, v.rgb, colorize_depth(v.depth)))
        stats[name] = profile_stats(scene, list(range(0, 100, 10)))
        print(f"{name:18s} missing {stats[name]['missing_depth']:.3f}  "
              f"RMS error (mm) {stats[name]['rms_error_mm']}")  # fmt: skip
    h, w = tiles[0][1].shape[:2]
    sheet = Image.new("RGB", (w * len(tiles), 2 * h + 16), "white")
    draw = ImageDraw.Draw(sheet)
    for i, (name, rgb, depth) in enumerate(tiles):
        draw.text((i * w + 4, 2), name, fill="black")
        sheet.paste(Image.fromarray(rgb), (i * w, 16))
        sheet.paste(Image.fromarray(depth), (i * w, 16 + h))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    sheet.save(args.out.with_suffix(".png"))
    record = {
        "what": "SynthRooms sensor profiles: missing depth and depth error by distance",
        "scene": {
            "seed": args.seed,
            "index": args.index,
            "frame_shown": args.frame,
            "frames_scored": list(range(0, 100, 10)),
        },  # fmt: skip
        "profiles": {k: dict(SENSOR_PROFILES[k]) for k in SENSOR_PROFILES},
        "results": stats,
        "command": " ".join([Path(sys.argv[0]).name, *sys.argv[1:]]),
        "git": git_info(Path(__file__).resolve().parent),
    }
    args.out.with_suffix(".json").write_text(json.dumps(record, indent=1) + "\n")
    print(f"wrote {args.out.with_suffix('.png')} and .json")
    return 0


if __name__ == "__main__":
    sys.exit(main())
