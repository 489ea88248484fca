"""``online3d synth``: SynthRooms scenes in one of the layouts the project reads (the export
layout, ScanNet's download layout, SceneNN's, RealSense recordings)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from online3d.data.synth.generate import SynthConfig, generate_dataset


def run_synth_command(args: argparse.Namespace) -> int:
    """``online3d synth``: generate scenes from parsed CLI arguments; returns 0 on success."""
    if len(args.frames) > 2:
        print("online3d synth: --frames takes N or MIN MAX", file=sys.stderr)
        return 2
    try:
        config = SynthConfig(
            frames=args.frames[0],
            frames_max=args.frames[1] if len(args.frames) == 2 else None,
            width=args.width,
            height=args.height,
            pose_jitter=args.pose_jitter,
            speed=tuple(args.speed),
            lookalikes=args.lookalikes,
            sensor_profile=getattr(args, "sensor", "kinect"),
        )
        layout = getattr(args, "layout", "export")
        raw = layout == "scannet-raw"
        if raw:
            from online3d.data.synth.scannet_raw import generate_raw_dataset

            paths = generate_raw_dataset(
                args.out, args.scenes, args.seed, config, progress=not args.quiet
            )
        elif layout == "scenenn":
            from online3d.data.synth.scenenn_raw import generate_scenenn_dataset as gen

            paths = gen(args.out, args.scenes, args.seed, config, progress=not args.quiet)
        elif layout == "realsense":
            from online3d.data.synth.realsense_raw import generate_realsense_dataset as gen

            paths = gen(args.out, args.scenes, args.seed, config, progress=not args.quiet)
        else:
            paths = generate_dataset(
                args.out, args.scenes, args.seed, config, preview=args.preview,
                progress=not args.quiet,
            )  # fmt: skip
    except ValueError as e:
        print(f"online3d synth: {e}", file=sys.stderr)
        return 2
    lengths = (
        str(config.frames) if config.frames_max is None
        else f"{config.frames}-{config.frames_max}"
    )  # fmt: skip
    mode = ", look-alike classes" if config.lookalikes else ""
    if config.sensor_profile != "kinect":
        mode += f", {config.sensor_profile} sensor"
    mode += ", ScanNet download layout (unaligned; run `online3d prepare scannet`)" if raw else ""
    if layout == "realsense":
        mode += (", RealSense recordings (<scene>.db3, ground-truth poses in <scene>.poses.txt;"
                 " replay with `online3d run --input <scene>.db3`)")  # fmt: skip
    if layout == "scenenn":
        from online3d.data.synth.scenenn_raw import prepare_hint

        mode += prepare_hint(config)
    print(
        f"wrote {len(paths)} SynthRooms scene(s) ({lengths} frames, "
        f"{config.width}x{config.height}{mode}) to {Path(args.out).resolve()}"
    )
    return 0
