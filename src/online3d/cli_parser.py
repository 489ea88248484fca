"""The ``online3d`` command line's parser: every sub-command's options, with help and
default, and the checks argparse does not do (an unknown flag named, with the closest one)."""

from __future__ import annotations

import argparse
import difflib
from collections.abc import Sequence

from online3d import __version__
from online3d.data.prepare.command import add_prepare_parser
from online3d.live.command import add_live_arguments

DEVICE_HELP = "cpu, cuda or cuda:N"


class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """argparse's help with ``(default: X)`` where a flag has a default worth showing."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        if (
            action.default in (None, False, argparse.SUPPRESS)
            or "default" in text
            or not action.option_strings
            or action.nargs == 0
        ):
            return text
        value = action.default
        if isinstance(value, list | tuple):
            value = " ".join(map(str, value))
        return f"{text} (default: {value})"


class _SubParser(argparse.ArgumentParser):
    def __init__(self, *args, **kwargs) -> None:  # noqa: ANN002, ANN003
        kwargs.setdefault("formatter_class", HelpFormatter)
        super().__init__(*args, **kwargs)


def unknown_flag(parser: argparse.ArgumentParser, argv: Sequence[str]) -> str | None:
    """The first flag of ``argv`` that the chosen sub-command does not know, with the closest
    known one (``"--inptu (did you mean --input?)"``); None when every flag is known.
    argparse itself would report a missing required flag first and never name the typo."""
    chosen: argparse.ArgumentParser = parser
    rest = list(argv)
    while True:
        subs = [a for a in chosen._actions if isinstance(a, argparse._SubParsersAction)]
        if not subs:
            break
        pos = next((i for i, t in enumerate(rest) if not t.startswith("-")), None)
        if pos is None or rest[pos] not in subs[0].choices:
            return None  # argparse reports the missing or unknown sub-command itself
        chosen, rest = subs[0].choices[rest[pos]], rest[pos + 1 :]
    known = [o for a in chosen._actions for o in a.option_strings]
    for token in rest:
        if token == "--":
            break
        if not token.startswith("--"):
            continue
        flag = token.split("=", 1)[0]
        if flag in known or sum(k.startswith(flag) for k in known) == 1:  # argparse prefixes
            continue
        close = difflib.get_close_matches(flag, known, n=1)
        return flag + (f" (did you mean {close[0]}?)" if close else "")
    return None


def _add_synth(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("synth", help="generate SynthRooms scenes in the ScanNet export layout")
    p.add_argument("--scenes", type=int, default=1, help="number of scenes")
    p.add_argument(
        "--frames",
        type=int,
        nargs="+",
        default=[300],
        metavar="N",
        help="frames per scene; two values MIN MAX draw each scene's length in that range",
    )
    p.add_argument("--out", required=True, help="output folder (one sub-folder per scene)")
    p.add_argument("--seed", type=int, default=0, help="random seed (deterministic output)")
    p.add_argument("--width", type=int, default=320, help="image width, pixels")
    p.add_argument("--height", type=int, default=240, help="image height, pixels")
    p.add_argument("--preview", action="store_true", help="write a contact-sheet PNG per scene")
    p.add_argument("--pose-jitter", type=float, default=0.0, help="pose noise, metres / radians")
    p.add_argument(
        "--speed",
        type=float,
        nargs=2,
        default=(0.01, 0.02),
        metavar=("MIN", "MAX"),
        help="camera metres per frame (0.01 0.02: a 30 Hz hand-held scan; 0.05 0.2 gives a "
        "keyframe stream that walks the whole room in ~100 frames)",
    )
    p.add_argument(
        "--lookalikes",
        action="store_true",
        help="context mode: tables / desks / counters, cabinets / bookshelves / fridges and "
        "doors / windows / pictures share one grammar per group, so only extent, placement "
        "and context tell them apart",
    )
    p.add_argument(
        "--sensor",
        choices=("kinect", "structured-light", "stereo", "mixed"),
        default="kinect",
        help="depth / colour sensor profile: kinect (Gaussian depth noise, the default); "
        "structured-light (Kinect v1-like) and stereo (RealSense D435-like): noise and steps "
        "in inverse depth, occlusion shadows, blob holes, white balance / gamma / brightness "
        "per frame; mixed: one of the three per scene",
    )
    p.add_argument(
        "--layout", choices=("export", "scannet-raw", "scenenn", "realsense"), default="export",
        help="export: the ScanNet export layout the data set readers read; "
        "scannet-raw: ScanNet's download layout (scans/<scene>/<scene>.sens, meshes, "
        "annotations, axisAlignment; an unaligned world) for `online3d prepare scannet`; "
        "scenenn: SceneNN's layout (<scene>/<scene>.ply + .xml, image/, depth/, "
        "trajectory.log; SceneNN's intrinsics scaled to --width x --height) for "
        "`online3d prepare scenenn`; realsense: RealSense recordings (<scene>.db3) with the "
        "ground-truth poses in <scene>.poses.txt (TUM) for `online3d run --input`",
    )  # fmt: skip
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def _add_train(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("train", help="train a model from an experiment config (a JSON file or "
                       "the name of a packaged one: online3d config --list)")  # fmt: skip
    p.add_argument("config", help="experiment JSON, or a packaged config's name "
                   "(e.g. semseg_synth_sv)")  # fmt: skip
    p.add_argument("--out", default=None, help="run folder (default: runs/<config name>)")
    p.add_argument("--resume", action="store_true", help="continue the run in the run folder")
    p.add_argument("--overwrite", action="store_true", help="start again in an existing folder")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument(
        "--stop-after", type=int, default=None, metavar="N",
        help="stop after N steps of this call with a checkpoint (the run keeps its schedule; "
        "--resume continues it)",
    )  # fmt: skip
    p.add_argument(
        "--device", default=None,
        help="cpu, cuda or cuda:N (default: the config's train.device); under torchrun cuda is "
        "each process's GPU (LOCAL_RANK)",
    )  # fmt: skip
    p.add_argument("--amp", choices=("none", "bf16", "fp16"), default=None,
                   help="mixed precision (default: the config's train.amp)")  # fmt: skip
    p.add_argument(
        "--workers", type=int, default=None, metavar="N",
        help="data-loader worker processes (default: the config's train.workers)",
    )  # fmt: skip
    p.add_argument(
        "--grad-accum", type=int, default=None, metavar="K",
        help="micro-batches per optimiser step (default: the config's train.grad_accum)",
    )  # fmt: skip


def _add_eval(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("eval", help="evaluate a checkpoint on held-out scenes")
    p.add_argument("checkpoint", help="run folder (or its model.safetensors)")
    p.add_argument("--data", help="scenes folder (default: the config's val_root)")
    p.add_argument("--max-scenes", type=int, default=None, metavar="N",
                   help="only the first N scenes (default: all)")  # fmt: skip
    p.add_argument("--points", type=int, default=None,
                   help="points per frame (default: the run's data.test.num_points)")  # fmt: skip
    p.add_argument("--device", default="cpu", help=DEVICE_HELP)
    p.add_argument(
        "--protocol", choices=("ours", "paper"), default="ours",
        help="'paper': semantics adds the authors' protocol (50 keyframes per room by "
        "floor(linspace), predictions moved to the mesh vertices by nearest neighbour; the "
        "paper's Table 1) to our voxel-level tables; detection scores the whole room at 5k "
        "points per keyframe against all its boxes (Table 2)",
    )  # fmt: skip
    p.add_argument(
        "--classes", choices=("scannet20", "scenenn16"), default="scannet20",
        help="semantics: scenenn16 adds the scene level over SceneNN's 16 classes",
    )  # fmt: skip
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def _add_benchmark(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("benchmark", help="the online benchmark (paper Table 3) on held-out scenes")
    p.add_argument("--task", choices=["semseg", "detection", "instance"], default="semseg",
                   help="which task's benchmark")  # fmt: skip
    p.add_argument("--data", required=True, help="folder of validation scenes")
    p.add_argument(
        "--method",
        action="append",
        required=True,
        help="a row: NAME:KIND=RUN_DIR, KIND one of offline, sv, online (repeat)",
    )
    p.add_argument(
        "--points", type=int, default=None,
        help="points per frame (default: the authors' test of the task: 20000 for semseg and "
        "instance, 5000 for detection)",
    )  # fmt: skip
    p.add_argument(
        "--max-keyframes", type=int, default=None,
        help="cap each room at this many keyframes, spread by floor(linspace), before it is "
        "split (default: the authors' test: 50 for semseg and instance; detection every "
        "keyframe; 0 = every keyframe)",
    )  # fmt: skip
    p.add_argument(
        "--columns", nargs="+", default=None, metavar="COLUMN",
        help="only these settings, e.g. --columns '1 seq' 'len 10' (default: all six)",
    )  # fmt: skip
    p.add_argument("--max-scenes", type=int, default=None, metavar="N",
                   help="only the first N scenes (default: all)")  # fmt: skip
    p.add_argument("--keyframe-interval", type=int, default=1, metavar="N",
                   help="every N-th frame of a scene is a keyframe")  # fmt: skip
    p.add_argument(
        "--out", default=None,
        help="result path without suffix (default: benchmarks/results/online_<task>)",
    )  # fmt: skip
    p.add_argument(
        "--append", action="store_true",
        help="add these rows to the table already at --out (same scenes and points)",
    )  # fmt: skip
    p.add_argument("--device", default="cpu", help=DEVICE_HELP)
    p.add_argument("--threads", type=int, default=2, help="torch threads")
    p.add_argument(
        "--classes", choices=("scannet20", "scenenn16"), default="scannet20",
        help="semantics: score over SceneNN's 16 classes (a SceneNN test set)",
    )  # fmt: skip
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def _add_demo(sub: argparse._SubParsersAction) -> None:
    from online3d.demo import DEMO_SEED

    p = sub.add_parser("demo", help="online vs single-view perception of a fresh SynthRooms scene")
    p.add_argument("--out", default="out/demo", help="folder for the pictures and the recording")
    p.add_argument("--seed", type=int, default=DEMO_SEED, help="the SynthRooms scene's seed")
    p.add_argument("--frames", type=int, default=60, help="keyframes streamed")
    p.add_argument("--points", type=int, default=None,
                   help="points per frame (default: the runs' data.test.num_points)")  # fmt: skip
    p.add_argument("--checkpoint", default="semantic",
                   help="online segmenter: a run folder or a shipped name")  # fmt: skip
    p.add_argument(
        "--sv-checkpoint", default=None,
        help="single-view segmenter run (default: the online run's model without adapters)",
    )  # fmt: skip
    p.add_argument("--detector", default="detection",
                   help="online detector: a run folder, a shipped name, or none")  # fmt: skip
    p.add_argument(
        "--sv-detector", default=None,
        help="FCAF3D-SV run (default: the online detector without adapters)",
    )  # fmt: skip
    p.add_argument(
        "--instances", default="instance",
        help="online instance model, adapters only (TD3D-SV is the run without its adapters): "
        "a run folder, a shipped name, or none",
    )  # fmt: skip
    p.add_argument(
        "--detail", choices=("compact", "full"), default="compact",
        help="stream.rrd: compact (the fused scene every few frames, a few MB) or full (every "
        "frame's points and scene, tens of MB)",
    )  # fmt: skip
    p.add_argument("--device", default="cpu", help=DEVICE_HELP)
    p.add_argument("--threads", type=int, default=2, help="torch threads")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def _add_run(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("run", help="online perception of a sequence, a recording or a live "
                       "RealSense camera (PNG + .rrd, optionally a live viewer)")  # fmt: skip
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--scannet", dest="input", help="ScanNet export folder")
    src.add_argument("--input", dest="input", help="any sequence: ScanNet, .sens, 7-Scenes, "
                     "TUM, SceneNN, or a RealSense recording (.bag, .db3)")  # fmt: skip
    src.add_argument("--realsense", action="store_true", help="a live RealSense camera")
    add_live_arguments(p)
    p.add_argument("--out", default="out/run", help="folder for the pictures and the recording")
    p.add_argument("--checkpoint", default="semantic",
                   help="segmenter: a run folder, a shipped name, or none")  # fmt: skip
    p.add_argument("--detector", default="detection",
                   help="detector: a run folder, a shipped name, or none")  # fmt: skip
    p.add_argument(
        "--instances", nargs="?", const="instance", default=None, metavar="RUN",
        help="instance segmentation with this instance run (alone: the shipped one); its "
        "boxes replace the detector's",
    )  # fmt: skip
    p.add_argument("--points", type=int, default=None,
                   help="points per frame (default: the runs' data.test.num_points)")  # fmt: skip
    p.add_argument("--keyframe-interval", type=int, default=1, metavar="N",
                   help="a sequence's every N-th frame is a keyframe")  # fmt: skip
    p.add_argument(
        "--gravity",
        choices=("auto", "on", "off"),
        default="auto",
        help="make the world z-up from the first 10 frames' surfaces and camera axes (auto: "
        "on for 7-Scenes and TUM, off for ScanNet / .sens / SynthRooms, whose worlds are z-up); "
        "the scene is reported in the aligned frame and summary.json records the transform",
    )
    p.add_argument("--detail", choices=("compact", "full"), default="compact",
                   help="stream.rrd detail (see online3d demo --help)")  # fmt: skip
    p.add_argument("--device", default="cpu", help=DEVICE_HELP)
    p.add_argument("--threads", type=int, default=2, help="torch threads")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def _add_export(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("export", help="compact copy of a run (config + fp16 weights) to ship")
    p.add_argument("run", help="run folder")
    p.add_argument("dest", help="destination folder")
    p.add_argument("--full-precision", action="store_true", help="keep float32 weights")
    p.add_argument(
        "--single-view",
        action="store_true",
        help="export the single-view model of an adapters-only online run (no adapters)",
    )


def _add_config(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("config", help="print a packaged experiment config (to edit and train: "
                       "online3d config NAME > my.json)")  # fmt: skip
    p.add_argument("name", nargs="?", default=None, help="the config's name (e.g. semseg_synth_sv)")
    p.add_argument("--list", action="store_true", help="list the packaged configs")


def _add_models(sub: argparse._SubParsersAction) -> None:
    sub.add_parser("models", help="list the shipped models: what they are, what they were "
                   "trained on and their saved benchmark figures")  # fmt: skip


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="online3d", formatter_class=HelpFormatter,
        description="Online 3D scene perception from posed RGB-D streams: semantic labels, 3D "
        "boxes and instance masks after every frame. One sub-command per job; "
        "online3d COMMAND --help for its options.",
    )  # fmt: skip
    parser.add_argument("--version", action="version", version=f"online3d {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_SubParser)
    _add_synth(sub)
    _add_train(sub)
    _add_eval(sub)
    _add_benchmark(sub)
    _add_demo(sub)
    _add_run(sub)
    _add_export(sub)
    add_prepare_parser(sub)
    _add_models(sub)
    _add_config(sub)
    return parser
