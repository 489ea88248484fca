"""Corrupt frames for ``bench_fuzz.py``, and the table of every corruption kind.

Each frame kind is a generator ``(rng, fields) -> fields``: it takes the ``Frame`` fields of a
valid frame as a dict and returns one (seeded, random) corruption of it, to be given to
``OnlinePerceiver.step()``. ``FRAME_KINDS`` and ``READER_KINDS`` list the kinds with what
each must give (see the docstring of ``bench_fuzz.py``); the reader kinds' corrupt files are
made in ``fuzz_reader_corruptions.py``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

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


# ----------------------------------------------------------------------------- the kinds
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
