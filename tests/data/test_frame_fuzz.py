"""Every kind of bad user input is refused by frame validation with an InvalidFrameError whose
message names the field (never a stray ValueError / TypeError / IndexError), and per-pixel
sensor garbage is masked instead. No model: ``Frame.from_mapping`` + ``preprocess_frame``."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from online3d.data.frame import MAX_DEPTH, Frame, InvalidFrameError
from online3d.data.preprocess import PreprocessConfig, preprocess_frame

H, W = 12, 16
CFG = PreprocessConfig(num_points=50)


def good() -> dict[str, object]:
    rng = np.random.default_rng(0)
    T = np.eye(4)
    T[:3, 3] = (1.0, 2.0, 1.5)
    return dict(
        rgb=rng.integers(0, 256, (H, W, 3), dtype=np.uint8),
        depth=rng.uniform(0.5, 4.0, (H, W)).astype(np.float32),
        K=np.array([[14.0, 0, (W - 1) / 2], [0, 14.0, (H - 1) / 2], [0, 0, 1]]),
        T_wc=T,
        index=5,
        source="fuzz",
    )


def validate(m: object) -> Frame:
    """What streaming does before a model sees the frame."""
    f = Frame.from_mapping(m)  # type: ignore[arg-type]
    preprocess_frame(f, CFG, min_points=1)
    return f


def put(**kw: object) -> Callable[[dict], dict]:
    return lambda d: {**d, **kw}


def edit(name: str, fn: Callable[[np.ndarray], object]) -> Callable[[dict], dict]:
    return lambda d: {**d, name: fn(np.array(d[name]))}


def drop(name: str) -> Callable[[dict], dict]:
    return lambda d: {k: v for k, v in d.items() if k != name}


def rot_x(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def pose_with(R: np.ndarray) -> Callable[[dict], dict]:
    def f(d: dict) -> dict:
        T = np.array(d["T_wc"])
        T[:3, :3] = R
        return {**d, "T_wc": T}

    return f


def set_row(a: np.ndarray, i: int, row: list[float]) -> np.ndarray:
    a = a.copy()
    a[i] = row
    return a


def set_col(a: np.ndarray, i: int, col: list[float]) -> np.ndarray:
    a = a.copy()
    a[:, i] = col
    return a


class _NoArray:
    def __array__(self, *a: object, **k: object) -> np.ndarray:
        raise RuntimeError("cannot be an array")


D = np.float32
CASES: list[tuple[str, Callable[[dict], dict], str, str]] = [
    # (id, corruption, field named in the message, words expected in the message)
    ("depth_all_nan", edit("depth", lambda a: np.full_like(a, np.nan)), "depth", "valid depth"),
    ("depth_all_inf", edit("depth", lambda a: np.full_like(a, np.inf)), "depth", "valid depth"),
    ("depth_all_negative", edit("depth", lambda a: -a), "depth", "valid depth"),
    ("depth_all_zero", edit("depth", np.zeros_like), "depth", "valid depth"),
    ("depth_out_of_range", edit("depth", lambda a: np.full_like(a, 9.0)), "depth", "valid"),
    ("depth_huge", edit("depth", lambda a: np.full_like(a, 1e6)), "depth", "beyond"),
    ("depth_mm_as_float", edit("depth", lambda a: a * 1000), "depth", "millimetres"),
    ("depth_uint16_mm", edit("depth", lambda a: (a * 1000).astype(np.uint16)), "depth", "scale"),
    ("depth_int32", edit("depth", lambda a: a.astype(np.int32)), "depth", "metres"),
    ("depth_bool", edit("depth", lambda a: a > 1), "depth", "float32"),
    ("depth_complex", edit("depth", lambda a: a.astype(np.complex64)), "depth", "dtype"),
    ("depth_strings", edit("depth", lambda a: a.astype(str)), "depth", "dtype"),
    ("depth_hw3", edit("depth", lambda a: np.stack([a] * 3, -1)), "depth", "colour"),
    ("depth_1hw", edit("depth", lambda a: a[None]), "depth", "depth[0]"),
    ("depth_1d", edit("depth", lambda a: a.ravel()), "depth", "(H, W)"),
    ("depth_scalar", put(depth=D(1.0)), "depth", "(H, W)"),
    ("depth_none", put(depth=None), "depth", "None"),
    ("depth_ragged_list", put(depth=[[1.0, 2.0], [1.0]]), "depth", "numpy array"),
    ("depth_no_array", put(depth=_NoArray()), "depth", "numpy array"),
    ("depth_object", put(depth=object()), "depth", "dtype object"),
    ("depth_huge_size", put(depth=np.broadcast_to(D(1), (40000, 40000))), "depth", "size"),
    ("depth_1_row", edit("depth", lambda a: a[:1]), "depth", "size"),
    ("depth_empty", put(depth=np.zeros((0, 0), D)), "depth", "size"),
    ("rgb_chw", edit("rgb", lambda a: a.transpose(2, 0, 1)), "rgb", "channel-first"),
    ("rgb_whc", edit("rgb", lambda a: a.transpose(1, 0, 2)), "rgb", "transposed"),
    ("rgb_grey", edit("rgb", lambda a: a[..., 0]), "rgb", "grey"),
    ("rgb_rgba", edit("rgb", lambda a: np.concatenate([a, a[..., :1]], -1)), "rgb", "RGBA"),
    ("rgb_2x", edit("rgb", lambda a: a.repeat(2, 0).repeat(2, 1)), "rgb", "resolution"),
    ("rgb_float01", edit("rgb", lambda a: a / 255.0), "rgb", "255"),
    ("rgb_uint16", edit("rgb", lambda a: a.astype(np.uint16)), "rgb", "uint8"),
    ("rgb_none", put(rgb=None), "rgb", "None"),
    ("rgb_string", put(rgb="image.jpg"), "rgb", "dtype"),
    ("pose_nan", edit("T_wc", lambda a: np.where(np.eye(4) > 0, np.nan, a)), "T_wc", "finite"),
    ("pose_inf", edit("T_wc", lambda a: np.where(a == 1, np.inf, a)), "T_wc", "finite"),
    ("pose_scaled", edit("T_wc", lambda a: a * [[1.5], [1.5], [1.5], [1]]), "T_wc", "rigid"),
    ("pose_shrunk", edit("T_wc", lambda a: a * [[0.5], [0.5], [0.5], [1]]), "T_wc", "rigid"),
    ("pose_shear", pose_with(np.array([[1, 0.3, 0], [0, 1, 0], [0, 0, 1]])), "T_wc", "rigid"),
    ("pose_mirror", pose_with(np.diag([1.0, 1.0, -1.0])), "T_wc", "det"),
    ("pose_bottom_row", edit("T_wc", lambda a: set_row(a, 3, [0, 0, 1, 1])), "T_wc", "bottom row"),
    ("pose_3x4", edit("T_wc", lambda a: a[:3]), "T_wc", "[0, 0, 0, 1]"),
    ("pose_3x3", put(T_wc=rot_x(0.3)), "T_wc", "(4, 4)"),
    ("pose_flat", edit("T_wc", lambda a: a.ravel()), "T_wc", "(4, 4)"),
    (
        "pose_millimetres",
        edit("T_wc", lambda a: set_col(a, 3, [1000.0, 2000.0, 1500.0, 1])),
        "T_wc",
        "origin",
    ),
    ("pose_none", put(T_wc=None), "T_wc", "None"),
    ("pose_bool", put(T_wc=np.eye(4, dtype=bool)), "T_wc", "bool"),
    ("K_zero_focal", edit("K", lambda a: a * [[0], [1], [1]]), "K", "positive"),
    ("K_negative_focal", edit("K", lambda a: a * [[-1], [-1], [1]]), "K", "positive"),
    ("K_nan", edit("K", lambda a: a * np.nan), "K", "non-finite"),
    ("K_2x2", put(K=np.eye(2)), "K", "3x3"),
    ("K_3x4", edit("K", lambda a: np.c_[a, np.zeros(3)]), "K", "3x3"),
    ("K_flat", edit("K", lambda a: a.ravel()), "K", "3x3"),
    ("K_skew", edit("K", lambda a: a + [[0, 100, 0], [0, 0, 0], [0, 0, 0]]), "K", "skew"),
    ("K_lower", edit("K", lambda a: a + [[0, 0, 0], [3, 0, 0], [0, 0, 0]]), "K", "pinhole"),
    ("K_homogeneous_scale", edit("K", lambda a: a * 2), "K", "pinhole"),
    ("K_aspect", edit("K", lambda a: a * [[5], [1], [1]]), "K", "differ"),
    ("K_tiny_focal", edit("K", lambda a: a * [[1e-3], [1e-3], [1]]), "K", "field of view"),
    ("K_huge_focal", edit("K", lambda a: a * [[1e4], [1e4], [1]]), "K", "field of view"),
    ("K_other_resolution", edit("K", lambda a: a * [[4], [4], [1]]), "K", "principal point"),
    ("K_is_pose", lambda d: {**d, "K": d["T_wc"]}, "K", "pose"),
    ("K_none", put(K=None), "K", "None"),
    ("index_negative", put(index=-3), "index", "non-negative"),
    ("index_float", put(index=2.5), "index", "int"),
    ("index_string", put(index="7"), "index", "int"),
    ("index_none", put(index=None), "index", "int"),
    ("index_bool", put(index=True), "index", "int"),
    ("timestamp_nan", put(timestamp=float("nan")), "timestamp", "finite"),
    ("timestamp_string", put(timestamp="now"), "timestamp", "finite"),
    ("source_int", put(source=12), "source", "str"),
    ("semantic_shape", put(semantic=np.zeros((H, W + 1), np.int64)), "semantic", "shape"),
    ("semantic_float", put(semantic=np.zeros((H, W))), "semantic", "integer"),
    ("semantic_range", put(semantic=np.full((H, W), -5)), "semantic", "[-1"),
    ("instance_negative", put(instance=np.full((H, W), -1, np.int32)), "instance", "[0"),
]


def test_case_ids_are_unique():
    ids = [c[0] for c in CASES]
    assert len(ids) == len(set(ids)) and len(ids) >= 60


@pytest.mark.parametrize("case", CASES, ids=[c[0] for c in CASES])
def test_corruption_is_invalid_frame_naming_field(case):
    _, corrupt, field_name, words = case
    with pytest.raises(InvalidFrameError) as e:
        validate(corrupt(good()))
    msg = str(e.value)
    assert f"field '{field_name}'" in msg, msg
    assert words in msg, msg
    assert "fuzz#" in msg or field_name in ("index", "source"), msg


@pytest.mark.parametrize(
    "m,words",
    [
        ({}, "missing required field(s) rgb, depth, K, T_wc"),
        ({k: v for k, v in good().items() if k != "K"}, "missing required field(s) K"),
        ({**good(), "pose": np.eye(4)}, "'pose' -> 'T_wc'"),
        ({**good(), 3: 1}, "keys must be field names"),
        ([1, 2, 3], "mapping of Frame fields"),
        (None, "mapping of Frame fields"),
    ],
)
def test_bad_mappings(m, words):
    with pytest.raises(InvalidFrameError) as e:
        validate(m)
    assert words in str(e.value)


def test_preprocess_refuses_non_frames():
    with pytest.raises(InvalidFrameError, match="expected a Frame"):
        preprocess_frame(good(), CFG)  # type: ignore[arg-type]


def test_per_pixel_garbage_is_masked_and_frame_kept():
    d = good()
    depth = np.array(d["depth"])
    rng = np.random.default_rng(1)
    junk = np.array([np.nan, np.inf, -np.inf, -2.0, 1e6, 3e38], np.float32)
    bad = rng.random(depth.shape) < 0.3
    depth[bad] = rng.choice(junk, bad.sum())
    f = validate({**d, "depth": depth})
    assert np.all(np.isfinite(f.depth)) and f.depth.max() <= MAX_DEPTH
    assert np.all(f.depth[bad] == 0) and np.all(f.depth[~bad] > 0)
    inp = preprocess_frame(f, CFG)
    assert np.all(np.isfinite(inp.points.numpy()))


def test_lenient_inputs_are_accepted_and_converted():
    d = good()
    K4 = np.eye(4)
    K4[:3, :3] = d["K"]
    f = validate(
        {
            **d,
            "depth": np.array(d["depth"], np.float64)[..., None].tolist(),  # nested lists
            "rgb": np.asarray(d["rgb"])[:, ::-1],  # non-contiguous view
            "K": K4.astype(np.float32),
            "T_wc": np.asarray(d["T_wc"]).tolist(),
            "index": np.int64(9),
            "source": Path("scans/fuzz"),
            "timestamp": np.float32(1.5),
            "semantic": np.full((H, W), -1, np.int16),
        }
    )
    assert f.depth.dtype == np.float32 and f.depth.shape == (H, W)
    assert f.rgb.flags.c_contiguous and f.K.shape == (3, 3) and f.T_wc.dtype == np.float64
    assert f.index == 9 and type(f.index) is int and f.source == "scans/fuzz"
    assert f.timestamp == 1.5 and f.semantic is not None and f.semantic.dtype == np.int64
    assert f.name == "scans/fuzz#9"


def test_sparse_but_valid_depth_gives_few_points():
    d = good()
    depth = np.zeros((H, W), np.float32)
    depth[3, 4] = 2.0
    f = validate({**d, "depth": depth})
    assert len(preprocess_frame(f, CFG, min_points=1).points) == 1
    with pytest.raises(InvalidFrameError, match="need at least 2"):
        preprocess_frame(f, CFG, min_points=2)


@pytest.mark.parametrize(
    "kw",
    [
        dict(num_points=0),
        dict(num_points=2.5),
        dict(min_depth=5.0, max_depth=1.0),
        dict(max_depth=float("nan")),
        dict(image_size=(0, 240)),
        dict(image_size=(320,)),
    ],
)
def test_bad_preprocess_config(kw):
    with pytest.raises(ValueError, match="PreprocessConfig"):
        PreprocessConfig(**kw)
