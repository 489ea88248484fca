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
import struct
import subprocess
import sys
import tempfile
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from PIL import Image
from tqdm import tqdm

from online3d.data.frame import Frame, InvalidFrameError
from online3d.data.preprocess import PreprocessConfig, preprocess_frame
from online3d.data.readers import ReaderError, ScanNetExportReader, SensReader, write_sens
from online3d.data.synth.generate import SynthConfig, SynthScene
from online3d.perceiver import OnlinePerceiver

ROOT = Path(__file__).resolve().parents[1]
ASSETS = ROOT / "src" / "online3d" / "assets"
Fields = dict[str, Any]


# ----------------------------------------------------------------------------- frame kinds
def _pick(rng: np.random.Generator, options: list[Callable[[], Any]]) -> Any:
    return options[int(rng.integers(len(options)))]()


def _with(d: Fields, **kw: Any) -> Fields:
    return {**d, **kw}


def _pose(d: Fields, R: np.ndarray | None = None, t: Any = None, row: Any = None) -> np.ndarray:
    T = np.array(d["T_wc"], dtype=np.float64)
    if R is not None:
        T[:3, :3] = R
    if t is not None:
        T[:3, 3] = t
    if row is not None:
        T[3] = row
    return T


def _k(d: Fields, **entries: float) -> np.ndarray:
    K = np.array(d["K"], dtype=np.float64)
    pos = {"fx": (0, 0), "fy": (1, 1), "cx": (0, 2), "cy": (1, 2), "s": (0, 1)}
    pos |= {"k10": (1, 0), "k20": (2, 0), "k21": (2, 1), "k22": (2, 2)}
    for name, v in entries.items():
        K[pos[name]] = v
    return K


class _NoArray:
    """An object whose conversion to an array fails (like a CUDA tensor)."""

    def __array__(self, *a: object, **k: object) -> np.ndarray:
        raise RuntimeError("no array for you")


def depth_nonfinite(rng: np.random.Generator, d: Fields) -> Fields:
    z = d["depth"]
    return _pick(
        rng,
        [
            lambda: _with(d, depth=np.full_like(z, np.nan)),
            lambda: _with(d, depth=np.full_like(z, np.inf)),
            lambda: _with(d, depth=np.where(rng.random(z.shape) < 0.5, np.nan, -np.inf)),
        ],
    )


def depth_negative(rng: np.random.Generator, d: Fields) -> Fields:
    z = d["depth"]
    return _pick(rng, [lambda: _with(d, depth=-z), lambda: _with(d, depth=np.full_like(z, -1.0))])


def depth_huge(rng: np.random.Generator, d: Fields) -> Fields:
    z = d["depth"]
    return _pick(
        rng,
        [
            lambda: _with(d, depth=np.full_like(z, 1e6)),
            lambda: _with(d, depth=(z * 1e30).astype(np.float32)),
            lambda: _with(d, depth=z.astype(np.float64) * 1e300),  # overflows float32
        ],
    )


def depth_float_millimetres(rng: np.random.Generator, d: Fields) -> Fields:
    return _with(d, depth=d["depth"] * 1000.0)


def depth_integer(rng: np.random.Generator, d: Fields) -> Fields:
    mm = np.rint(d["depth"] * 1000)
    return _pick(
        rng,
        [
            lambda: _with(d, depth=mm.astype(np.uint16)),
            lambda: _with(d, depth=mm.astype(np.int32)),
            lambda: _with(d, depth=d["depth"].astype(np.uint8)),
        ],
    )


def depth_no_valid_pixel(rng: np.random.Generator, d: Fields) -> Fields:
    z = d["depth"]
    return _pick(
        rng,
        [
            lambda: _with(d, depth=np.zeros_like(z)),
            lambda: _with(d, depth=np.full_like(z, 0.05)),  # all closer than min_depth
            lambda: _with(d, depth=np.full_like(z, float(rng.uniform(9, 90)))),  # beyond max
        ],
    )


def depth_bad_array(rng: np.random.Generator, d: Fields) -> Fields:
    z = d["depth"]
    return _pick(
        rng,
        [
            lambda: _with(d, depth=np.stack([z] * 3, -1)),
            lambda: _with(d, depth=z[None]),
            lambda: _with(d, depth=z.ravel()),
            lambda: _with(d, depth=z[:-1]),
            lambda: _with(d, depth=z.T.copy()),
            lambda: _with(d, depth=np.float32(1.0)),
            lambda: _with(d, depth=z > 1),
            lambda: _with(d, depth=z.astype(np.complex64)),
            lambda: _with(d, depth=z.astype(str)),
        ],
    )


def rgb_layout(rng: np.random.Generator, d: Fields) -> Fields:
    c = d["rgb"]
    return _pick(
        rng,
        [
            lambda: _with(d, rgb=c.transpose(2, 0, 1).copy()),
            lambda: _with(d, rgb=c.transpose(1, 0, 2).copy()),
            lambda: _with(d, rgb=c[..., 0].copy()),
            lambda: _with(d, rgb=np.concatenate([c, c[..., :1]], -1)),
            lambda: _with(d, rgb=c.repeat(2, 0).repeat(2, 1)),
            lambda: _with(d, rgb=c[::2, ::2].copy()),
        ],
    )


def rgb_dtype(rng: np.random.Generator, d: Fields) -> Fields:
    c = d["rgb"]
    return _pick(
        rng,
        [
            lambda: _with(d, rgb=c.astype(np.float32) / 255),
            lambda: _with(d, rgb=c.astype(np.float64)),
            lambda: _with(d, rgb=c.astype(np.uint16) * 257),
            lambda: _with(d, rgb=c.astype(np.int64)),
            lambda: _with(d, rgb=c > 128),
        ],
    )


def pose_nonfinite(rng: np.random.Generator, d: Fields) -> Fields:
    T = _pose(d)
    i, j = int(rng.integers(4)), int(rng.integers(4))
    T[i, j] = rng.choice([np.nan, np.inf, -np.inf])
    return _with(d, T_wc=T)


def pose_non_rigid(rng: np.random.Generator, d: Fields) -> Fields:
    R = _pose(d)[:3, :3]
    s = float(rng.choice([rng.uniform(0.3, 0.97), rng.uniform(1.03, 3.0)]))
    shear = np.eye(3)
    shear[0, 1] = rng.uniform(0.05, 1.0)
    return _pick(
        rng,
        [
            lambda: _with(d, T_wc=_pose(d, R=R * s)),
            lambda: _with(d, T_wc=_pose(d, R=R @ shear)),
            lambda: _with(d, T_wc=_pose(d, R=R @ np.diag([1.0, 1.0, -1.0]))),
            lambda: _with(d, T_wc=_pose(d, R=rng.normal(size=(3, 3)))),
            lambda: _with(d, T_wc=_pose(d, R=np.zeros((3, 3)))),
        ],
    )


def pose_bad_layout(rng: np.random.Generator, d: Fields) -> Fields:
    T = _pose(d)
    return _pick(
        rng,
        [
            lambda: _with(d, T_wc=_pose(d, row=[0.0, 0.0, 1.0, 1.0])),
            lambda: _with(d, T_wc=_pose(d, row=[0.0, 0.0, 0.0, 2.0])),
            lambda: _with(d, T_wc=T[:3]),
            lambda: _with(d, T_wc=T[:3, :3]),
            lambda: _with(d, T_wc=T.ravel()),
            lambda: _with(d, T_wc=_pose(d, t=T[:3, 3] * 1000 + 1e4)),  # millimetres
            lambda: _with(d, T_wc=np.eye(4, dtype=bool)),
        ],
    )


def k_bad_focal(rng: np.random.Generator, d: Fields) -> Fields:
    return _pick(
        rng,
        [
            lambda: _with(d, K=_k(d, fx=0.0)),
            lambda: _with(d, K=_k(d, fx=-d["K"][0][0], fy=-d["K"][1][1])),
            lambda: _with(d, K=_k(d, fy=np.nan)),
            lambda: _with(d, K=_k(d, fx=np.inf)),
        ],
    )


def k_garbage(rng: np.random.Generator, d: Fields) -> Fields:
    K = np.array(d["K"], dtype=np.float64)
    return _pick(
        rng,
        [
            lambda: _with(d, K=_k(d, s=float(rng.uniform(0.2, 10)) * K[0, 0])),
            lambda: _with(d, K=_k(d, k10=3.0)),
            lambda: _with(d, K=_k(d, k22=2.0)),
            lambda: _with(d, K=_k(d, fx=K[0, 0] * 5)),
            lambda: _with(d, K=K * [[1e-3], [1e-3], [1]]),
            lambda: _with(d, K=K * [[1e4], [1e4], [1]]),
            lambda: _with(d, K=K * [[4], [4], [1]]),  # intrinsics of a 4x larger image
            lambda: _with(d, K=np.eye(2)),
            lambda: _with(d, K=np.c_[K, np.zeros(3)]),
            lambda: _with(d, K=K.ravel()),
            lambda: _with(d, K=d["T_wc"]),  # K and pose swapped
        ],
    )


def missing_or_none(rng: np.random.Generator, d: Fields) -> Fields:
    name = str(rng.choice(["rgb", "depth", "K", "T_wc"]))
    return _pick(
        rng,
        [
            lambda: _with(d, **{name: None}),
            lambda: {k: v for k, v in d.items() if k != name},
            lambda: {},
        ],
    )


def unknown_keys(rng: np.random.Generator, d: Fields) -> Fields:
    return _pick(
        rng,
        [
            lambda: {**{k: v for k, v in d.items() if k != "T_wc"}, "pose": d["T_wc"]},
            lambda: {**{k: v for k, v in d.items() if k != "K"}, "intrinsics": d["K"]},
            lambda: {**d, "color": d["rgb"]},
            lambda: {**d, "confidence": np.ones_like(d["depth"])},
        ],
    )


def non_array_types(rng: np.random.Generator, d: Fields) -> Fields:
    name = str(rng.choice(["rgb", "depth", "K", "T_wc"]))
    return _pick(
        rng,
        [
            lambda: _with(d, **{name: "frame.png"}),
            lambda: _with(d, **{name: object()}),
            lambda: _with(d, **{name: [[1.0, 2.0], [3.0]]}),
            lambda: _with(d, **{name: {"data": 1}}),
            lambda: _with(d, **{name: _NoArray()}),
            lambda: _with(d, **{name: 3.5}),
        ],
    )


def absurd_size(rng: np.random.Generator, d: Fields) -> Fields:
    def both(h: int, w: int) -> Fields:
        depth = np.broadcast_to(np.float32(2.0), (h, w))
        rgb = np.broadcast_to(np.uint8(100), (h, w, 3))
        return _with(d, depth=depth, rgb=rgb)

    return _pick(
        rng,
        [
            lambda: both(40000, 40000),
            lambda: both(1, 10**6),
            lambda: both(1, 1),
            lambda: both(0, 0),
            lambda: both(1, 64),
        ],
    )


def bad_metadata(rng: np.random.Generator, d: Fields) -> Fields:
    return _pick(
        rng,
        [
            lambda: _with(d, index=-int(rng.integers(1, 100))),
            lambda: _with(d, index=float(rng.uniform(0, 100))),
            lambda: _with(d, index="12"),
            lambda: _with(d, index=None),
            lambda: _with(d, index=True),
            lambda: _with(d, index=2**70),
            lambda: _with(d, timestamp=float("nan")),
            lambda: _with(d, timestamp="yesterday"),
            lambda: _with(d, source=42),
        ],
    )


def bad_labels(rng: np.random.Generator, d: Fields) -> Fields:
    h, w = d["depth"].shape
    return _pick(
        rng,
        [
            lambda: _with(d, semantic=np.zeros((w, h), np.int64)),
            lambda: _with(d, semantic=np.zeros((h, w), np.float32)),
            lambda: _with(d, semantic=np.full((h, w), -7, np.int64)),
            lambda: _with(d, instance=np.full((h, w), -1, np.int32)),
            lambda: _with(d, instance=np.zeros((h, w, 1), np.int32)),
        ],
    )


def depth_pixel_garbage(rng: np.random.Generator, d: Fields) -> Fields:
    z = d["depth"].copy()
    bad = rng.random(z.shape) < rng.uniform(0.01, 0.4)
    junk = np.array([np.nan, np.inf, -np.inf, -1.0, 1e6, 3e38], np.float32)
    z[bad] = rng.choice(junk, int(bad.sum()))
    return _with(d, depth=z)


def lenient_inputs(rng: np.random.Generator, d: Fields) -> Fields:
    K4 = np.eye(4)
    K4[:3, :3] = d["K"]
    return _pick(
        rng,
        [
            lambda: _with(d, K=np.asarray(d["K"]).tolist(), T_wc=np.asarray(d["T_wc"]).tolist()),
            lambda: _with(d, depth=d["depth"].astype(np.float64)[..., None]),
            lambda: _with(d, depth=d["depth"].astype(np.float16)),
            lambda: _with(d, K=K4, index=np.int64(d["index"]), source=Path("scans") / "fuzz"),
            lambda: _with(d, rgb=np.asfortranarray(d["rgb"]), depth=d["depth"][:, :]),
            lambda: _with(d, timestamp=np.float32(12.5)),
        ],
    )


def resolution_change(rng: np.random.Generator, d: Fields) -> Fields:
    K = np.array(d["K"], dtype=np.float64)
    half = K.copy()
    half[:2] *= 0.5
    half[0, 2], half[1, 2] = (K[0, 2] + 0.5) / 2 - 0.5, (K[1, 2] + 0.5) / 2 - 0.5
    crop = K.copy()
    crop[0, 2] -= 8
    crop[1, 2] -= 6
    return _pick(
        rng,
        [
            lambda: _with(d, depth=d["depth"][::2, ::2], rgb=d["rgb"][::2, ::2], K=half),
            lambda: _with(d, depth=d["depth"][6:-6, 8:-8], rgb=d["rgb"][6:-6, 8:-8], K=crop),
        ],
    )


def sparse_depth(rng: np.random.Generator, d: Fields) -> Fields:
    z = d["depth"]
    keep = np.zeros(z.size, bool)
    keep[rng.choice(z.size, int(rng.integers(1, 21)), replace=False)] = True
    return _with(d, depth=np.where(keep.reshape(z.shape), np.maximum(z, 0.5), 0).astype(np.float32))


# ----------------------------------------------------------------------------- reader kinds
@dataclass
class ReaderFixtures:
    """Pristine tiny files the reader kinds corrupt copies of."""

    scannet: Path
    sens: Path
    work: Path
    frames: int


def write_scannet_export(root: Path, frames: list[Frame]) -> None:
    """A minimal ScanNet export scene: color/*.jpg, depth/*.png (mm), pose/*.txt, intrinsic."""
    for sub in ("color", "depth", "pose", "intrinsic"):
        (root / sub).mkdir(parents=True, exist_ok=True)
    K4 = np.eye(4)
    K4[:3, :3] = frames[0].K
    np.savetxt(root / "intrinsic" / "intrinsic_depth.txt", K4, fmt="%.6f")
    np.savetxt(root / "intrinsic" / "intrinsic_color.txt", K4, fmt="%.6f")
    for i, f in enumerate(frames):
        Image.fromarray(f.rgb).save(root / "color" / f"{i}.jpg", quality=90)
        mm = np.clip(np.rint(f.depth * 1000), 0, 65535).astype(np.uint16)
        Image.fromarray(mm).save(root / "depth" / f"{i}.png")
        np.savetxt(root / "pose" / f"{i}.txt", f.T_wc, fmt="%.9f")


def _truncate(path: Path, rng: np.random.Generator) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: int(rng.integers(0, max(1, int(len(data) * 0.9))))])


def _sens_layout(path: Path) -> tuple[int, list[tuple[int, int, int]]]:
    """(offset of the frame count, [(frame start, colour bytes, depth bytes)]) of a .sens."""
    data = path.read_bytes()
    (n_name,) = struct.unpack_from("<Q", data, 4)
    tail = 4 + 8 + n_name + 256
    count_at = tail + struct.calcsize("<ii4If")
    (n,) = struct.unpack_from("<Q", data, count_at)
    pos, frames = count_at + 8, []
    for _ in range(n):
        c, dep = struct.unpack_from("<2Q", data, pos + 64 + 16)
        frames.append((pos, c, dep))
        pos += 96 + c + dep
    return count_at, frames


def reader_kind(name: str, fx: ReaderFixtures, rng: np.random.Generator) -> tuple[Path, Path, str]:
    """Corrupt a fresh copy; returns (what to open, the file that must be named, expected)."""
    work = Path(tempfile.mkdtemp(dir=fx.work))
    i = int(rng.integers(fx.frames))
    if name.startswith("sens"):
        path = work / "scene0000_00.sens"
        shutil.copy(fx.sens, path)
        data = bytearray(path.read_bytes())
        count_at, frames = _sens_layout(path)
        if name == "sens_truncated":
            end = frames[-1][0] + 96 + frames[-1][1] + frames[-1][2]
            path.write_bytes(bytes(data[: int(rng.integers(0, end))]))
        elif name == "sens_depth_corrupt":
            start, c, dep = frames[i]
            at = start + 96 + c + int(rng.integers(dep))
            data[at] ^= int(rng.integers(1, 256))
            path.write_bytes(bytes(data))
        elif name == "sens_header_corrupt":
            which = int(rng.integers(5))
            if which == 0:
                struct.pack_into("<I", data, 0, int(rng.integers(5, 2**32)))  # version
            elif which == 1:
                struct.pack_into("<Q", data, count_at, int(rng.integers(10**4, 2**40)))
            elif which == 2:
                struct.pack_into("<i", data, count_at - 28, 7)  # colour compression
            elif which == 3:
                struct.pack_into("<I", data, count_at - 12, 0)  # depth width
            else:
                struct.pack_into("<f", data, count_at - 4, 0.0)  # depth shift
            path.write_bytes(bytes(data))
        return path, path, "reader"
    root = work / "scene0000_00"
    shutil.copytree(fx.scannet, root)
    if name == "scannet_depth_truncated":
        bad = root / "depth" / f"{i}.png"
        _truncate(bad, rng)
    elif name == "scannet_color_truncated":
        bad = root / "color" / f"{i}.jpg"
        _truncate(bad, rng)
    elif name == "scannet_image_garbage":
        bad = root / str(rng.choice(["depth", "color"])) / f"{i}.png"
        if bad.parent.name == "color":
            bad = bad.with_suffix(".jpg")
        which = int(rng.integers(3))
        if which == 0:
            bad.write_bytes(rng.integers(0, 256, int(rng.integers(0, 4096)), np.uint8).tobytes())
        elif which == 1:
            data = bytearray(bad.read_bytes())
            data[:16] = rng.integers(0, 256, 16, np.uint8).tobytes()
            bad.write_bytes(bytes(data))
        elif bad.parent.name == "depth":  # an 8-bit colour PNG where 16-bit depth belongs
            Image.fromarray(np.zeros((8, 8, 3), np.uint8)).save(bad, format="PNG")
        else:
            bad.write_bytes(b"")
    elif name == "scannet_pose_corrupt":
        bad = root / "pose" / f"{i}.txt"
        bad.write_bytes(
            _pick(
                rng,
                [
                    lambda: b"",
                    lambda: b"1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0\n",
                    lambda: b"pose lost\n",
                    lambda: bytes(rng.integers(128, 256, 64, np.uint8)),
                    lambda: b"1 0 0 0 0 1 0 0 0 0 1 0 0 0 0 1 5\n",
                ],
            )
        )
    elif name == "scannet_intrinsic_corrupt":
        bad = root / "intrinsic" / "intrinsic_depth.txt"
        which = int(rng.integers(3))
        if which == 0:
            bad.unlink()
        else:
            bad.write_bytes(b"" if which == 1 else b"fx fy cx cy\n")
    elif name == "scannet_file_missing":
        bad = root / str(rng.choice(["color", "pose"])) / f"{i}.txt"
        if bad.parent.name == "color":
            bad = bad.with_suffix(".jpg")
        bad.unlink()
    elif name == "scannet_pose_non_rigid":
        bad = root / "pose" / f"{i}.txt"
        T = np.loadtxt(bad)
        T[:3, :3] *= rng.uniform(1.2, 3.0)
        np.savetxt(bad, T)
        return root, bad, "reader-frame"
    else:
        raise ValueError(f"unknown reader kind {name}")
    return root, bad, "reader"


def open_reader(path: Path) -> list[Frame]:
    reader = SensReader(path) if path.suffix == ".sens" else ScanNetExportReader(path)
    return list(reader)


# ----------------------------------------------------------------------------- the run
@dataclass(frozen=True)
class Kind:
    name: str
    expect: str  # "skip" | "accept" | "either" | "reader" | "reader-frame" | "valid"
    make: Callable[[np.random.Generator, Fields], Fields] | None = None


FRAME_KINDS = [
    Kind("depth_nonfinite", "skip", depth_nonfinite),
    Kind("depth_negative", "skip", depth_negative),
    Kind("depth_huge", "skip", depth_huge),
    Kind("depth_float_millimetres", "skip", depth_float_millimetres),
    Kind("depth_integer", "skip", depth_integer),
    Kind("depth_no_valid_pixel", "skip", depth_no_valid_pixel),
    Kind("depth_bad_array", "skip", depth_bad_array),
    Kind("rgb_layout", "skip", rgb_layout),
    Kind("rgb_dtype", "skip", rgb_dtype),
    Kind("pose_nonfinite", "skip", pose_nonfinite),
    Kind("pose_non_rigid", "skip", pose_non_rigid),
    Kind("pose_bad_layout", "skip", pose_bad_layout),
    Kind("K_bad_focal", "skip", k_bad_focal),
    Kind("K_garbage", "skip", k_garbage),
    Kind("missing_or_none", "skip", missing_or_none),
    Kind("unknown_keys", "skip", unknown_keys),
    Kind("non_array_types", "skip", non_array_types),
    Kind("absurd_size", "skip", absurd_size),
    Kind("bad_metadata", "skip", bad_metadata),
    Kind("bad_labels", "skip", bad_labels),
    Kind("depth_pixel_garbage", "accept", depth_pixel_garbage),
    Kind("lenient_inputs", "accept", lenient_inputs),
    Kind("resolution_change", "accept", resolution_change),
    Kind("sparse_depth", "either", sparse_depth),
]
READER_KINDS = [
    Kind("scannet_depth_truncated", "reader"),
    Kind("scannet_color_truncated", "reader"),
    Kind("scannet_image_garbage", "reader"),
    Kind("scannet_pose_corrupt", "reader"),
    Kind("scannet_intrinsic_corrupt", "reader"),
    Kind("scannet_file_missing", "reader"),
    Kind("scannet_pose_non_rigid", "reader-frame"),
    Kind("sens_truncated", "reader"),
    Kind("sens_depth_corrupt", "reader"),
    Kind("sens_header_corrupt", "reader"),
]
VALID = Kind("valid", "valid")
PROCESSED = ("accept", "either")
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
    p.add_argument("--segmenter", type=Path, default=ASSETS / "semseg_synth_online_adapters")
    p.add_argument("--detector", type=Path, default=ASSETS / "det_synth_online_adapters_long")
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
