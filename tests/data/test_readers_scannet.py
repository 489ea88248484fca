"""ScanNetExportReader: the real slambook fixture and tiny synthetic scenes built here."""

from __future__ import annotations

import pickle
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from online3d.data.frame import IGNORE_LABEL, InvalidFrameError
from online3d.data.readers import ReaderError, ScanNetExportReader, open_sequence
from online3d.geometry.camera import depth_reprojection_error

REAL_FIXTURE = Path(__file__).resolve().parents[1] / "fixtures" / "slambook_dining"

H, W = 6, 8  # depth resolution of the synthetic scenes; colour is written at 2x
K_DEPTH = np.array([[10.0, 0, 3.5, 0], [0, 10.0, 2.5, 0], [0, 0, 1, 0], [0, 0, 0, 1]])

# raw ScanNet id -> NYU40 id of the test TSV, and the SCANNET20 index each should give
TSV_ROWS = {1: 1, 3: 5, 7: 39, 9: 13, 12: 0}
EXPECTED_SCANNET20 = {
    0: IGNORE_LABEL,
    1: 0,
    3: 4,
    7: 19,
    9: IGNORE_LABEL,
    12: IGNORE_LABEL,
    50: IGNORE_LABEL,
}


def _save_matrix(path: Path, m: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(" ".join(f"{v:.8f}" for v in row) for row in m) + "\n")


def _pose(i: int) -> np.ndarray:
    T = np.eye(4)
    T[0, 3] = float(i)
    return T


def _blocks(ids: np.ndarray) -> np.ndarray:
    """(H, W) values -> (2H, 2W) image of 2x2 blocks (any nearest resize recovers ids)."""
    return np.kron(ids, np.ones((2, 2), dtype=ids.dtype))


def _label_ids(i: int) -> np.ndarray:
    vals = np.array(sorted(EXPECTED_SCANNET20), dtype=np.uint16)
    return vals[(np.arange(H * W) + i) % len(vals)].reshape(H, W)


def _depth_mm(i: int) -> np.ndarray:
    return (1000 + 10 * i + np.arange(H * W, dtype=np.uint16).reshape(H, W)).astype(np.uint16)


def _color(i: int) -> np.ndarray:
    return np.full((2 * H, 2 * W, 3), (20 * i, 100, 200 - 10 * i), dtype=np.uint8)


def make_scene(root: Path, n: int = 12, labels: bool = False, tsv_at: Path | None = None) -> Path:
    """A ScanNet-export scene with frames 0..n-1 (colour at 2x depth size, jpg)."""
    for sub in ("color", "depth", "pose"):
        (root / sub).mkdir(parents=True, exist_ok=True)
    _save_matrix(root / "intrinsic" / "intrinsic_depth.txt", K_DEPTH)
    _save_matrix(root / "intrinsic" / "intrinsic_color.txt", K_DEPTH * [[2], [2], [1], [1]])
    for i in range(n):
        Image.fromarray(_color(i)).save(root / "color" / f"{i}.jpg", quality=95)
        Image.fromarray(_depth_mm(i)).save(root / "depth" / f"{i}.png")
        _save_matrix(root / "pose" / f"{i}.txt", _pose(i))
        if labels:
            (root / "label-filt").mkdir(exist_ok=True)
            (root / "instance-filt").mkdir(exist_ok=True)
            Image.fromarray(_blocks(_label_ids(i))).save(root / "label-filt" / f"{i}.png")
            inst = _blocks((np.arange(H * W).reshape(H, W) % 4 + i).astype(np.uint8))
            Image.fromarray(inst).save(root / "instance-filt" / f"{i}.png")
    if tsv_at is not None:
        lines = ["id\traw_category\tcategory\tnyu40id"]
        lines += [f"{raw}\tcat{raw}\tcat{raw}\t{nyu}" for raw, nyu in TSV_ROWS.items()]
        (tsv_at / "scannetv2-labels.combined.tsv").write_text("\n".join(lines) + "\n")
    return root


# ---------------------------------------------------------------------------- real fixture


def test_real_fixture_shapes_and_depth_range():
    r = ScanNetExportReader(REAL_FIXTURE)
    assert len(r) == 5 and r.name == "slambook_dining"
    frames = list(r)
    assert [f.index for f in frames] == [0, 1, 2, 3, 4]
    for f in frames:
        assert f.rgb.shape == (480, 640, 3) and f.rgb.dtype == np.uint8
        assert f.depth.shape == (480, 640) and f.depth.dtype == np.float32
        valid = f.depth[f.depth > 0]
        assert 0.5 < valid.min() and valid.max() < 10.0  # PROVENANCE: 0.7 .. 9.8 m
        assert 0.6 < len(valid) / f.depth.size < 0.8  # about 70 % valid
        assert f.source == "slambook_dining" and f.semantic is None
        np.testing.assert_allclose(f.K, [[518, 0, 325.5], [0, 519, 253.5], [0, 0, 1]])
    # depth is png / 1000 exactly
    raw = np.asarray(Image.open(REAL_FIXTURE / "depth" / "3.png")).astype(np.float32) / 1000
    np.testing.assert_array_equal(frames[3].depth, raw)


def test_real_fixture_poses_are_consistent():
    f3, f4 = ScanNetExportReader(REAL_FIXTURE).frame(3), ScanNetExportReader(REAL_FIXTURE).frame(4)
    good = float(np.median(depth_reprojection_error(f3, f4)))
    assert good < 0.05  # measured 0.026 m
    # a wrong pose must be clearly worse (measured 1.8 m and 1.1 m)
    wrong_identity = float(np.median(depth_reprojection_error(f3, f4.with_(T_wc=np.eye(4)))))
    f0 = ScanNetExportReader(REAL_FIXTURE).frame(0)
    wrong_swap = float(np.median(depth_reprojection_error(f3.with_(T_wc=f0.T_wc), f4)))
    for wrong in (wrong_identity, wrong_swap):
        assert wrong > 0.3 and wrong > 10 * good


# ---------------------------------------------------------------------- synthetic scenes


def test_numeric_order_frames_and_colour_resize(tmp_path):
    root = make_scene(tmp_path / "scene0001_00")
    r = ScanNetExportReader(root)
    assert r.frame_ids == list(range(12)) and len(r) == 12
    frames = list(r)
    assert [f.index for f in frames] == list(range(12))
    for i, f in enumerate(frames):
        assert f.T_wc[0, 3] == i  # pose i belongs to frame i (10 and 11 after 9)
        np.testing.assert_array_equal(f.depth, _depth_mm(i).astype(np.float32) / 1000)
        assert f.rgb.shape == (H, W, 3)
        assert np.abs(f.rgb.astype(int) - _color(i)[0, 0].astype(int)).max() <= 4
        np.testing.assert_array_equal(f.K, K_DEPTH[:3, :3])
        assert f.source == "scene0001_00" and f.semantic is None and f.instance is None
    np.testing.assert_array_equal(r.K_color, K_DEPTH[:3, :3] * [[2], [2], [1]])
    assert r.frame(-1).index == 11 and r.frame(10).index == 10
    with pytest.raises(IndexError):
        r.frame(12)


def test_keyframe_interval_and_max_frames(tmp_path):
    root = make_scene(tmp_path / "s")
    assert ScanNetExportReader(root, keyframe_interval=5).frame_ids == [0, 5, 10]
    r = ScanNetExportReader(root, keyframe_interval=2, max_frames=4)
    assert len(r) == 4 and [f.index for f in r] == [0, 2, 4, 6]
    with pytest.raises(ValueError, match="keyframe_interval"):
        ScanNetExportReader(root, keyframe_interval=0)


def test_inf_pose_skipped_with_one_warning(tmp_path):
    root = make_scene(tmp_path / "s")
    for i in (5, 10):
        (root / "pose" / f"{i}.txt").write_text(("-inf " * 4 + "\n") * 4)
    with pytest.warns(UserWarning, match=r"skipping 2 frame.*ids 5, 10") as rec:
        r = ScanNetExportReader(root)
    assert len(rec) == 1
    assert len(r) == 10 and [f.index for f in r] == [0, 1, 2, 3, 4, 6, 7, 8, 9, 11]
    with pytest.warns(UserWarning, match="ids 5, 10"):
        r = ScanNetExportReader(root, keyframe_interval=5)
    assert r.frame_ids == [0]


def test_labels_mapped_to_scannet20(tmp_path):
    root = make_scene(
        tmp_path / "ds" / "scans" / "scene0002_00", n=3, labels=True, tsv_at=tmp_path / "ds"
    )  # the TSV sits in the grandparent
    r = ScanNetExportReader(root)
    assert r.has_labels
    for i, f in enumerate(r):
        expected = np.vectorize(EXPECTED_SCANNET20.get)(_label_ids(i))
        np.testing.assert_array_equal(f.semantic, expected)
        assert f.semantic.dtype == np.int64
        np.testing.assert_array_equal(f.instance, np.arange(H * W).reshape(H, W) % 4 + i)
        assert f.instance.dtype == np.int32
    assert ScanNetExportReader(root, load_labels=False).frame(0).semantic is None


def test_labels_without_tsv_say_where_they_looked(tmp_path):
    root = make_scene(tmp_path / "a" / "b" / "scene", n=2, labels=True)
    with pytest.raises(ReaderError, match="label_map=") as e:
        ScanNetExportReader(root)
    assert str((tmp_path / "a").resolve()) in str(e.value)
    tsv_dir = tmp_path / "elsewhere"
    tsv_dir.mkdir()
    make_scene(tmp_path / "unused", n=1, tsv_at=tsv_dir)
    r = ScanNetExportReader(root, label_map=tsv_dir / "scannetv2-labels.combined.tsv")
    assert r.frame(1).semantic is not None


def test_missing_files_name_the_file(tmp_path):
    root = make_scene(tmp_path / "s", n=3)
    (root / "pose" / "2.txt").unlink()
    with pytest.raises(ReaderError, match=r"pose.2\.txt"):
        ScanNetExportReader(root)
    root = make_scene(tmp_path / "t", n=3)
    (root / "intrinsic" / "intrinsic_depth.txt").unlink()
    with pytest.raises(ReaderError, match="intrinsic_depth.txt: file not found"):
        ScanNetExportReader(root)
    root = make_scene(tmp_path / "u", n=3)
    (root / "color" / "1.jpg").unlink()
    with pytest.raises(ReaderError, match=r"color.1\.jpg"):
        ScanNetExportReader(root)


def test_corrupt_or_truncated_pose_names_the_file(tmp_path):
    root = make_scene(tmp_path / "s", n=3)
    (root / "pose" / "1.txt").write_text("1 0 0 0\n0 1 0 0\n0 0 1")
    with pytest.raises(ReaderError, match=r"1\.txt: expected 4x4 = 16 numbers, got 11"):
        ScanNetExportReader(root)
    (root / "pose" / "1.txt").write_text("not a pose")
    with pytest.raises(ReaderError, match=r"1\.txt: .*non-numeric"):
        ScanNetExportReader(root)


def test_non_rigid_pose_raises_invalid_frame_naming_files(tmp_path):
    root = make_scene(tmp_path / "s", n=2)
    _save_matrix(root / "pose" / "1.txt", np.diag([2.0, 2.0, 2.0, 1.0]))
    r = ScanNetExportReader(root)
    r.frame(0)
    with pytest.raises(InvalidFrameError, match=r"rotation is not rigid.*pose.1\.txt"):
        r.frame(1)


def test_lazy_truncated_depth_and_corrupt_colour(tmp_path, monkeypatch):
    root = make_scene(tmp_path / "s", n=4)
    data = (root / "depth" / "2.png").read_bytes()
    (root / "depth" / "2.png").write_bytes(data[: len(data) // 2])
    (root / "color" / "3.jpg").write_bytes(b"\xff\xd8 this is not a jpeg")

    opened = []
    real_open = Image.open
    monkeypatch.setattr(Image, "open", lambda *a, **k: opened.append(a) or real_open(*a, **k))
    r = ScanNetExportReader(root)
    assert opened == []  # construction lists files, decodes none
    it = iter(r)
    assert next(it).index == 0 and next(it).index == 1
    assert len(opened) == 4
    with pytest.raises(ReaderError, match=r"depth.2\.png: cannot decode"):
        next(it)
    with pytest.raises(ReaderError, match=r"color.3\.jpg: cannot decode"):
        r.frame(3)


def test_eight_bit_depth_is_rejected(tmp_path):
    root = make_scene(tmp_path / "s", n=1)
    Image.fromarray(np.zeros((H, W), np.uint8)).save(root / "depth" / "0.png")
    with pytest.raises(ReaderError, match=r"0\.png: expected a single-channel 16-bit PNG"):
        ScanNetExportReader(root).frame(0)


def test_open_sequence_detects_export_and_rejects_unknown(tmp_path):
    root = make_scene(tmp_path / "s", n=3)
    r = open_sequence(root, keyframe_interval=2)
    assert isinstance(r, ScanNetExportReader) and r.frame_ids == [0, 2]
    (tmp_path / "junk").mkdir()
    with pytest.raises(ReaderError, match="known formats: ScanNet export.*sens.*7-Scenes.*TUM"):
        open_sequence(tmp_path / "junk")
    with pytest.raises(ReaderError, match="does not exist"):
        open_sequence(tmp_path / "nothing")
    with pytest.raises(TypeError, match="ScanNetExportReader takes label_map"):
        open_sequence(root, K=np.eye(3))


def test_reader_pickles_for_worker_processes(tmp_path):
    r = ScanNetExportReader(make_scene(tmp_path / "s", n=3), keyframe_interval=2)
    r2 = pickle.loads(pickle.dumps(r))
    assert r2.frame_ids == [0, 2]
    np.testing.assert_array_equal(r2.frame(1).depth, r.frame(1).depth)
