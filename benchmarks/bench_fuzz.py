"""Fuzz the streaming API and the readers with corrupt input.

Streams ``--frames`` events (default 10,000) through an :class:`OnlinePerceiver` built from
the shipped checkpoints. Each event is, at random (seeded), either a valid frame of a small
generated SynthRooms scan (cycled; the perceiver is reset every ``--reset-every`` events to
keep the fused scene small) or one corruption of the next valid frame, given to ``step()`` as
a dict of ``Frame`` fields, or a corrupted copy of a tiny ScanNet export / ``.sens`` file
read through the readers. Kinds and what each must give:

- ``skip``: the returned state has ``skipped=True`` and ``perceiver.state_dict()`` is exactly
  as before (tensors compared with ``torch.equal``, recursively);
- ``accept``: per-pixel garbage and lenient-but-valid inputs are processed, and the fused
  scene stays finite;
- ``either``: a frame with only a handful of valid pixels may be processed or skipped;
- ``reader``: the reader raises its documented ``ReaderError`` naming the corrupt file
  (``reader-frame``: a valid file with an invalid pose raises ``InvalidFrameError`` naming
  the file, as documented in ``readers/common.py:build_frame``).

Per kind it counts crashes (an exception escaping ``step()``, or a reader error of another
type or not naming the file), state changes caused by skipped (or crashed) frames, corrupt
inputs wrongly accepted, valid inputs wrongly skipped, and *validation gaps*: the same input
checked without a model (``Frame.from_mapping`` + ``preprocess_frame(..., min_points=1)``)
not giving an ``InvalidFrameError`` (so a skip, if any, came from somewhere else). Prints a
table and writes JSON (default ``benchmarks/results/bench_fuzz.json``).

The corruption kinds live in ``fuzz_corruptions.py`` (corrupt frames and the table of
kinds with their expectations) and ``fuzz_reader_corruptions.py`` (corrupt reader files).

Timing and the defaults (2-core CPU shared with other jobs, ``OMP_NUM_THREADS=1``, both
shipped models): a processed frame costs 0.4-0.85 s depending on the machine's load (mostly
the image model at the checkpoints' 320x240 input, nearly independent of ``--num-points``:
408 ms at 2000 points vs 442 ms at 500 when measured on a quiet machine), a skipped corrupt
frame 1-10 ms plus about 10 ms for the state_dict snapshot and comparison, a reader event
10-50 ms. So valid frames are 3 % of the events (``--valid-ratio``) and the accept / either
kinds, which are processed, are sampled with weight 0.1 (``--accept-weight``; about 1.3 % of
the events): about 430 model steps in 10,000 events, 6-10 minutes in all. ``--frames 500``
takes about a minute.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_fuzz.py --frames 500
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from online3d.data.frame import Frame, InvalidFrameError
from online3d.data.preprocess import PreprocessConfig, preprocess_frame
from online3d.data.readers import ReaderError, write_sens
from online3d.data.synth.generate import SynthConfig, SynthScene
from online3d.perceiver import OnlinePerceiver
from online3d.shipped import shipped_path

sys.path.insert(0, str(Path(__file__).resolve().parent))  # the sibling fuzz_* modules

from fuzz_corruptions import FRAME_KINDS, PROCESSED, READER_KINDS, VALID, Fields, Kind  # noqa: E402
from fuzz_reader_corruptions import (  # noqa: E402
    ReaderFixtures,
    open_reader,
    reader_kind,
    write_scannet_export,
)

ROOT = Path(__file__).resolve().parents[1]
COLUMNS = ("crashes", "state_changes", "wrongly_accepted", "wrongly_skipped", "validation_gaps")


def clone(x: Any) -> Any:
    """Deep copy of a state_dict (tensors cloned)."""
    if isinstance(x, torch.Tensor):
        return x.detach().clone()
    if isinstance(x, dict):
        return {k: clone(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return type(x)(clone(v) for v in x)
    if isinstance(x, np.ndarray):
        return x.copy()
    return copy.deepcopy(x)


def first_difference(a: Any, b: Any, where: str = "state") -> str | None:
    """Path of the first difference between two state_dicts (exact), or None."""
    if type(a) is not type(b):
        return f"{where}: type {type(a).__name__} vs {type(b).__name__}"
    if isinstance(a, torch.Tensor):
        same = a.dtype == b.dtype and a.shape == b.shape and torch.equal(a, b)
        return None if same else f"{where}: tensor {tuple(a.shape)} vs {tuple(b.shape)}"
    if isinstance(a, np.ndarray):
        return None if np.array_equal(a, b) and a.dtype == b.dtype else f"{where}: array"
    if isinstance(a, dict):
        if a.keys() != b.keys():
            return f"{where}: keys {sorted(map(str, a))} vs {sorted(map(str, b))}"
        for k in a:
            diff = first_difference(a[k], b[k], f"{where}.{k}")
            if diff:
                return diff
        return None
    if isinstance(a, (list, tuple)):
        if len(a) != len(b):
            return f"{where}: length {len(a)} vs {len(b)}"
        for i, (u, v) in enumerate(zip(a, b, strict=True)):
            diff = first_difference(u, v, f"{where}[{i}]")
            if diff:
                return diff
        return None
    return None if a == b else f"{where}: {a!r} vs {b!r}"


def validation_error(inp: Fields, pre: PreprocessConfig) -> BaseException | None:
    """What validation alone (no model) says about an input: None when it passes."""
    try:
        preprocess_frame(Frame.from_mapping(inp), pre, None, min_points=1)
    except Exception as e:  # noqa: BLE001 - classifying is the point
        return e
    return None


def scene_is_finite(state: Any) -> bool:
    arrays = [state.points, state.scores, state.boxes, state.box_scores]
    arrays += [a for a in (state.frame_points, state.frame_scores) if a is not None]
    return all(np.all(np.isfinite(np.asarray(a))) for a in arrays)


def fields_of(f: Frame) -> Fields:
    return dict(rgb=f.rgb, depth=f.depth, K=f.K, T_wc=f.T_wc, index=f.index, source=f.source)


class Tally:
    def __init__(self, examples: int) -> None:
        self.rows: dict[str, dict[str, Any]] = {}
        self.examples = examples

    def row(self, kind: Kind) -> dict[str, Any]:
        if kind.name not in self.rows:
            self.rows[kind.name] = {"expect": kind.expect, "n": 0, "skipped": 0, "seconds": 0.0}
            self.rows[kind.name] |= {c: 0 for c in COLUMNS} | {"examples": []}
        return self.rows[kind.name]

    def note(self, row: dict[str, Any], column: str, text: str) -> None:
        row[column] += 1
        if len(row["examples"]) < self.examples:
            row["examples"].append(f"{column}: {text[:400]}")


def run(args: argparse.Namespace) -> dict[str, Any]:
    torch.manual_seed(args.seed)
    rng = np.random.default_rng(args.seed)
    t_setup = time.perf_counter()
    cfg = SynthConfig(
        frames=args.scene_frames, width=args.width, height=args.height, speed=(0.05, 0.2)
    )
    frames = list(SynthScene.sample(args.seed, 0, cfg).frames())
    perceiver = OnlinePerceiver.from_checkpoint(
        args.segmenter, detector=args.detector, num_points=args.num_points
    )
    tmp = Path(tempfile.mkdtemp(prefix="bench_fuzz_"))
    fx = ReaderFixtures(tmp / "pristine" / "scene0000_00", tmp / "scene0000_00.sens", tmp, 3)
    write_scannet_export(fx.scannet, frames[: fx.frames])
    write_sens(fx.sens, frames[: fx.frames])
    assert len(open_reader(fx.scannet)) == fx.frames and len(open_reader(fx.sens)) == fx.frames
    setup_s = time.perf_counter() - t_setup

    kinds = FRAME_KINDS + READER_KINDS
    # processed kinds (accept / either) cost a full model step each: sample them less often
    weights = np.array([args.accept_weight if k.expect in PROCESSED else 1.0 for k in kinds])
    weights /= weights.sum()
    tally = Tally(args.examples)
    snap: Any = None  # state_dict clone of the current state, None when stale
    cursor = 0
    valid_s = 0.0
    t0 = time.perf_counter()
    try:
        for event in tqdm(range(args.frames), desc="fuzz", disable=args.no_progress):
            if event and event % args.reset_every == 0:
                perceiver.reset()
                snap = None
            is_valid = rng.random() < args.valid_ratio
            kind = VALID if is_valid else kinds[int(rng.choice(len(kinds), p=weights))]
            row = tally.row(kind)
            row["n"] += 1
            if kind.expect.startswith("reader"):
                t = time.perf_counter()
                check_reader(kind, fx, rng, tally, row)
                row["seconds"] += time.perf_counter() - t
                continue
            base = frames[cursor % len(frames)]
            if kind is VALID:
                cursor += 1
                inp: Any = base if event % 2 else fields_of(base)
                gap = None
            else:
                assert kind.make is not None
                inp = kind.make(rng, fields_of(base))
                gap = validation_error(inp, perceiver.preprocess)
                if kind.expect == "skip" and not isinstance(gap, InvalidFrameError):
                    what = "accepted" if gap is None else f"{type(gap).__name__}: {gap}"
                    tally.note(row, "validation_gaps", what)
                if kind.expect == "accept" and gap is not None:
                    tally.note(row, "validation_gaps", f"{type(gap).__name__}: {gap}")
            if snap is None:
                snap = clone(perceiver.state_dict())
            t = time.perf_counter()
            state, crash = None, None
            try:
                state = perceiver.step(inp)
            except Exception as e:  # noqa: BLE001 - counting them is the point
                crash = e
            dt = time.perf_counter() - t
            row["seconds"] += dt
            if kind is VALID:
                valid_s += dt
            if crash is not None:
                tally.note(row, "crashes", f"{type(crash).__name__}: {crash}")
            processed = state is not None and not state.skipped
            if state is not None and state.skipped:
                row["skipped"] += 1
            if processed:
                snap = None
                if kind.expect == "skip":
                    tally.note(row, "wrongly_accepted", f"gap={gap!r}")
                if not scene_is_finite(state):
                    tally.note(row, "crashes", "accepted frame made the scene non-finite")
            else:
                after = clone(perceiver.state_dict())
                diff = first_difference(snap, after)
                if diff:
                    why = state.reason if state is not None else repr(crash)
                    tally.note(row, "state_changes", f"{diff} ({why})")
                snap = after
                if kind.expect in ("accept", "valid") and state is not None:
                    tally.note(row, "wrongly_skipped", state.reason)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    wall = time.perf_counter() - t0
    return summarise(args, tally, wall, valid_s, setup_s)


def check_reader(
    kind: Kind, fx: ReaderFixtures, rng: np.random.Generator, tally: Tally, row: dict[str, Any]
) -> None:
    path, bad, expect = reader_kind(kind.name, fx, rng)
    try:
        got = open_reader(path)
    except ReaderError as e:
        if expect != "reader":
            tally.note(row, "crashes", f"ReaderError where InvalidFrameError was expected: {e}")
        elif str(bad) not in str(e):
            tally.note(row, "crashes", f"ReaderError not naming {bad}: {e}")
    except InvalidFrameError as e:
        if expect != "reader-frame":
            tally.note(row, "crashes", f"InvalidFrameError instead of ReaderError: {e}")
        elif str(bad) not in str(e):
            tally.note(row, "crashes", f"InvalidFrameError not naming {bad}: {e}")
    except Exception as e:  # noqa: BLE001 - counting them is the point
        tally.note(row, "crashes", f"{type(e).__name__} from the reader: {e}")
    else:
        tally.note(row, "wrongly_accepted", f"{len(got)} frames read from corrupt {bad}")
    finally:
        shutil.rmtree(path.parent, ignore_errors=True)


def git_commit() -> str:
    try:
        out = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True, text=True, check=True
        )
        return out.stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def summarise(
    args: argparse.Namespace, tally: Tally, wall: float, valid_s: float, setup_s: float
) -> dict[str, Any]:
    rows = tally.rows
    order = [k.name for k in [VALID, *FRAME_KINDS, *READER_KINDS] if k.name in rows]
    total = {c: sum(rows[k][c] for k in order) for c in ("n", "skipped", *COLUMNS)}
    n_valid = rows.get("valid", {}).get("n", 0)
    total |= {
        "seconds": wall,
        "fps_overall": total["n"] / wall if wall else 0.0,
        "fps_valid": n_valid / valid_s if valid_s else 0.0,
        "ms_per_valid_frame": 1000 * valid_s / n_valid if n_valid else 0.0,
    }
    corrupt = [k for k in order if k != "valid"]
    n_corrupt = sum(rows[k]["n"] for k in corrupt)
    total["ms_per_corrupt_event"] = (
        1000 * sum(rows[k]["seconds"] for k in corrupt) / n_corrupt if n_corrupt else 0.0
    )
    for k in order:
        rows[k]["ms"] = 1000 * rows[k]["seconds"] / rows[k]["n"]
    return {
        "benchmark": "bench_fuzz",
        "git_commit": git_commit(),
        "args": {k: str(v) if isinstance(v, Path) else v for k, v in vars(args).items()},
        "torch": torch.__version__,
        "torch_threads": torch.get_num_threads(),
        "cpu_count": os.cpu_count(),
        "python": platform.python_version(),
        "platform": platform.platform(),
        "setup_seconds": setup_s,
        "kinds": {k: rows[k] for k in order},
        "total": total,
        "goal_met": total["crashes"] == 0 and total["state_changes"] == 0,
    }


def print_table(res: dict[str, Any]) -> None:
    head = (
        "kind",
        "expect",
        "n",
        "skipped",
        "crash",
        "state",
        "accepted",
        "skipped!",
        "gaps",
        "ms",
    )
    fmt = "{:<26} {:>12} {:>5} {:>7} {:>5} {:>5} {:>8} {:>8} {:>5} {:>7}"
    print(fmt.format(*head))
    for name, r in [*res["kinds"].items(), ("TOTAL", res["total"] | {"expect": ""})]:
        ms = r.get("ms", 1000 * r["seconds"] / max(r["n"], 1))
        vals = [r[c] for c in ("n", "skipped", *COLUMNS)]
        print(fmt.format(name, r["expect"], *vals, f"{ms:.1f}"))
    t = res["total"]
    print(
        f"columns: crash = exception escaping step() / wrong reader error; state = state_dict "
        f"changed by a skipped frame; accepted = corrupt input processed; skipped! = valid "
        f"input skipped; gaps = validation alone did not give InvalidFrameError\n"
        f"{t['n']} events in {t['seconds']:.1f} s: {t['fps_overall']:.1f} events/s overall, "
        f"{t['fps_valid']:.2f} valid frames/s ({t['ms_per_valid_frame']:.0f} ms per valid "
        f"frame, {t['ms_per_corrupt_event']:.1f} ms per corrupt event); goal (0 crashes, 0 "
        f"state changes) {'met' if res['goal_met'] else 'NOT met'}"
    )
    for name, r in res["kinds"].items():
        for ex in r["examples"]:
            print(f"  {name}: {ex}")


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--frames", type=int, default=10_000, help="events to stream")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--valid-ratio", type=float, default=0.03, help="share of events that are valid frames"
    )
    p.add_argument(
        "--accept-weight",
        type=float,
        default=0.1,
        help="sampling weight of the accept / either kinds (model steps) relative to 1 for "
        "the skip and reader kinds",
    )
    p.add_argument("--num-points", type=int, default=2000, help="points sampled per frame")
    p.add_argument("--reset-every", type=int, default=300, help="reset the perceiver every N")
    p.add_argument("--scene-frames", type=int, default=40, help="frames of the generated scan")
    p.add_argument("--width", type=int, default=160)
    p.add_argument("--height", type=int, default=120)
    p.add_argument("--segmenter", type=Path, default=shipped_path("semantic"))
    p.add_argument("--detector", type=Path, default=shipped_path("detection"))
    p.add_argument("--examples", type=int, default=3, help="messages kept per kind and column")
    p.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "bench_fuzz.json")
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)
    if args.frames < 1 or args.reset_every < 1 or not 0 <= args.valid_ratio <= 1:
        p.error("need --frames >= 1, --reset-every >= 1 and 0 <= --valid-ratio <= 1")
    if not args.accept_weight > 0:
        p.error("need --accept-weight > 0")
    return args


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # one "skipped frame" warning per corrupt event
        res = run(args)
    print_table(res)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(res, indent=2) + "\n")
    print(f"wrote {args.out}")
    return 0 if res["goal_met"] else 1


if __name__ == "__main__":
    sys.exit(main())
