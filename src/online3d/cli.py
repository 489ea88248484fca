"""The ``online3d`` command line: one sub-command per job.

Each sub-command's options are declared here; the work is done by a function of the package
that the sub-command imports lazily (so ``online3d --help`` stays fast).
"""

from __future__ import annotations

import argparse
import itertools
import os
import sys
from typing import Any

from online3d.allocator import tune_allocator
from online3d.cli_parser import build_parser, unknown_flag


def main(argv: list[str] | None = None) -> int:
    """Run a sub-command. Errors about the user's input (files, configs, checkpoints, frames)
    end the program with their message; set ``ONLINE3D_DEBUG=1`` for the traceback."""
    parser = build_parser()
    typo = unknown_flag(parser, sys.argv[1:] if argv is None else argv)
    if typo is not None:
        parser.error(f"unknown flag {typo}")
    args = parser.parse_args(argv)
    check_device(getattr(args, "device", None))
    tune_allocator()  # every command allocates per-frame buffers (online3d.allocator)
    # recorded in benchmark provenance: the command as the user typed it
    args.command_line = ["online3d", *(sys.argv[1:] if argv is None else argv)]
    try:
        return _dispatch(args)
    except (ValueError, FileNotFoundError, KeyError) as e:
        if os.environ.get("ONLINE3D_DEBUG"):
            raise
        raise SystemExit(f"online3d {args.command}: {e}") from e


def check_device(device: str | None) -> None:
    """A ``--device`` value the machine can use, or one line saying what to do.

    Raises:
        SystemExit: not cpu / cuda / cuda:N, or CUDA asked of a torch without it.
    """
    if device is None:
        return
    text = device.strip().lower()
    if text == "cpu":
        return
    head, _, index = text.partition(":")
    if head != "cuda" or (index and not index.isdigit()):
        raise SystemExit(f"online3d: --device {device}: choose cpu, cuda or cuda:N")
    import torch

    if not torch.cuda.is_available():
        build = "a CPU build" if torch.version.cuda is None else f"CUDA {torch.version.cuda}"
        raise SystemExit(
            f"online3d: --device {device}: this torch ({torch.__version__}, {build}) has no "
            "CUDA device; install a CUDA build of torch (README, Install) or use --device cpu"
        )
    if index and int(index) >= torch.cuda.device_count():
        raise SystemExit(f"online3d: --device {device}: this machine has "
                         f"{torch.cuda.device_count()} GPU(s)")  # fmt: skip


def _dispatch(args: argparse.Namespace) -> int:
    if args.command == "synth":
        from online3d.data.synth.command import run_synth_command

        return run_synth_command(args)
    if args.command == "train":
        from online3d.train.command import run_train_command

        return run_train_command(args)
    if args.command == "eval":
        from online3d.train.checkpoint import load_config

        task = load_config(args.checkpoint).task
        if task == "instance":
            from online3d.eval.instance_eval import run_eval_instance_command

            return run_eval_instance_command(args)
        if task == "detection":
            from online3d.eval.detection_eval import run_eval_detection_command

            return run_eval_detection_command(args)
        from online3d.eval.evaluate import run_eval_command

        return run_eval_command(args)
    if args.command == "benchmark":
        if args.out is None:
            args.out = f"benchmarks/results/online_{args.task}"
        if args.classes != "scannet20" and args.task != "semseg":
            raise SystemExit(
                f"online3d benchmark: --classes {args.classes} is for semantics; the "
                f"{args.task} task scores the 18 ScanNet object classes"
            )
        if args.task == "detection":
            from online3d.eval.detection_benchmark import run_detection_benchmark_command

            return run_detection_benchmark_command(args)
        if args.task == "instance":
            from online3d.eval.instance_benchmark import run_instance_benchmark_command

            return run_instance_benchmark_command(args)
        from online3d.eval.benchmark import run_benchmark_command

        return run_benchmark_command(args)
    if args.command == "demo":
        from online3d.demo import run_demo_command

        return run_demo_command(args)
    if args.command == "export":
        from online3d.train.export import run_export_command

        return run_export_command(args)
    if args.command == "run":
        return _run_sequence(args)
    if args.command == "config":
        from online3d.shipped import config_names, config_path

        if args.list or args.name is None:
            print("\n".join(config_names()))
            return 0
        print(config_path(args.name).read_text(), end="")
        return 0
    if args.command == "models":
        from online3d.shipped_info import print_models

        return print_models()
    if args.command == "prepare":
        from online3d.data.prepare.command import run_prepare_command

        return run_prepare_command(args)
    raise AssertionError(args.command)


def _run_sequence(args: argparse.Namespace) -> int:
    """``online3d run``: stream a recorded sequence through the online perceiver.

    The reader is opened with ``open_sequence(..., gravity=args.gravity)``, so the perceiver
    fuses (and scene.png / stream.rrd show) the scene in the aligned world, and
    ``summary.json`` gets a ``gravity`` entry with the transform used (``T_align``: original
    world -> reported world).
    """
    from pathlib import Path

    import torch

    from online3d.data.readers import detect_format, gravity_record, open_sequence
    from online3d.demo import _print_summary, run_perception
    from online3d.factory.perceivers import check_run, load_run_perceivers
    from online3d.fileio import atomic_write_json
    from online3d.live.session import is_live, run_live_command
    from online3d.viz.live import viewer_sinks
    from online3d.viz.recording import DETAILS

    if is_live(args):
        return run_live_command(args)
    for flag in ("checkpoint", "detector", "instances"):  # before any data or model is read
        check_run(getattr(args, flag), f"--{flag}")
    if args.max_frames is not None and args.max_frames < 1:
        raise SystemExit(f"online3d run: --max-frames must be >= 1, got {args.max_frames}")
    torch.set_num_threads(args.threads)
    kwargs = {"keyframe_interval": args.keyframe_interval} if args.keyframe_interval > 1 else {}
    reader = open_sequence(args.input, gravity=args.gravity, **kwargs)
    frames: Any = reader
    total = len(reader)
    if args.max_frames is not None:
        frames, total = itertools.islice(reader, args.max_frames), min(total, args.max_frames)
    gravity = gravity_record(reader, args.gravity, detect_format(args.input))
    if not args.quiet:
        print(f"gravity: {gravity['description']}")
    perceivers = load_run_perceivers(args)
    out = Path(args.out)
    live = viewer_sinks(args.viewer, print) if args.viewer else None
    summary = run_perception(perceivers, frames, out, reader.name, progress=not args.quiet,
                             total=total, live=live, detail=DETAILS[args.detail])  # fmt: skip
    summary["gravity"] = gravity
    atomic_write_json(out / "summary.json", summary)  # run_perception's, plus the transform
    _print_summary(summary, out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
