"""7-Scenes and TUM RGB-D readers on tiny folders written here."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from online3d.data.readers import (
    GravityAligned,
    ReaderError,
    SevenScenesReader,
    TumReader,
    detect_format,
    open_sequence,
)
from online3d.data.readers.tum import interpolate_pose, quat_to_matrix, slerp


def _rotz(deg: float) -> np.ndarray:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


# ------------------------------------------------------------------------------ 7-Scenes


def make_7scenes(seq: Path, n: int, h: int = 480, w: int = 640, color: str = "color.png") -> None:
    seq.mkdir(parents=True)
    for i in range(n):
        mm = np.full((h, w), 1500 + 100 * i, np.uint16)
        mm[0, :5] = 65535  # invalid
        Image.fromarray(mm).save(seq / f"frame-{i:06d}.depth.png")
        Image.fromarray(np.full((h, w, 3), (i * 30, 60, 90), np.uint8)).save(
            seq / f"frame-{i:06d}.{color}", format="PNG" if color.endswith("png") else "JPEG"
        )
        T = np.eye(4)
        T[:3, 3] = (0.1 * i, 0, 0)
        (seq / f"frame-{i:06d}.pose.txt").write_text(
            "\n".join("\t".join(f"{v:.6e}" for v in row) for row in T)
        )


def test_7scenes_default_intrinsics_depth_and_pose(tmp_path):
    seq = tmp_path / "chess" / "seq-01"
    make_7scenes(seq, 3)
    r = SevenScenesReader(seq)
    assert len(r) == 3 and r.name == "chess_seq-01"
    for i, f in enumerate(r):
        assert f.index == i and f.source == "chess_seq-01"
        np.testing.assert_array_equal(f.K, [[585, 0, 320], [0, 585, 240], [0, 0, 1]])
        assert (f.depth[0, :5] == 0).all()  # 65535 -> invalid
        np.testing.assert_array_equal(f.depth[1:], np.float32(1500 + 100 * i) / np.float32(1000))
        assert f.T_wc[0, 3] == pytest.approx(0.1 * i)
        assert tuple(f.rgb[5, 5]) == (i * 30, 60, 90)
    raw = open_sequence(seq, keyframe_interval=2, gravity="off")
    assert isinstance(raw, SevenScenesReader) and raw.frame_ids == [0, 2]
    np.testing.assert_array_equal(raw.pose(-1), raw.frame(1).T_wc)  # without decoding images
    # 7-Scenes worlds are not z-up: by default the reader comes gravity-aligned
    aligned = open_sequence(seq, keyframe_interval=2)
    assert isinstance(aligned, GravityAligned) and isinstance(aligned.source, SevenScenesReader)
    assert aligned.frame_ids == [0, 2] and len(aligned) == 2
    for f, g in zip(raw, aligned, strict=True):
        np.testing.assert_allclose(g.T_wc, aligned.T_align @ f.T_wc)
        np.testing.assert_array_equal(g.depth, f.depth)


def test_7scenes_k_override_resize_and_errors(tmp_path):
    seq = tmp_path / "fire" / "seq-02"
    make_7scenes(seq, 2, h=6, w=8)
    Image.fromarray(np.full((12, 16, 3), 77, np.uint8)).save(seq / "frame-000001.color.png")
    K = [[8.0, 0, 3.5], [0, 8.0, 2.5], [0, 0, 1]]
    r = SevenScenesReader(seq, K=K)
    f = r.frame(1)
    np.testing.assert_array_equal(f.K, K)
    assert f.rgb.shape == (6, 8, 3) and (f.rgb == 77).all()
    (seq / "frame-000001.depth.png").write_bytes(b"garbage")
    with pytest.raises(ReaderError, match=r"frame-000001\.depth\.png: cannot decode"):
        r.frame(1)
    (seq / "frame-000000.pose.txt").unlink()
    with pytest.raises(ReaderError, match=r"frame-000000\.pose\.txt: file not found"):
        SevenScenesReader(seq, K=K)


@pytest.mark.parametrize("color", ["color.jpg", "color.jpeg", "color.JPG"])
def test_7scenes_jpeg_colour(tmp_path, color):
    seq = tmp_path / "heads" / "seq-01"
    make_7scenes(seq, 3, h=24, w=32, color=color)
    assert detect_format(seq) == "7scenes"
    r = open_sequence(seq, gravity="off", K=[[30.0, 0, 15.5], [0, 30.0, 11.5], [0, 0, 1]])
    assert isinstance(r, SevenScenesReader) and len(r) == 3
    for i, f in enumerate(r):
        assert f.rgb.shape == (24, 32, 3)
        assert np.abs(f.rgb.astype(int) - (i * 30, 60, 90)).max() <= 3  # JPEG, flat colour
        np.testing.assert_array_equal(f.depth[1:], np.float32(1500 + 100 * i) / np.float32(1000))


def test_7scenes_mixed_colour_and_missing_colour(tmp_path):
    seq = tmp_path / "office" / "seq-03"
    make_7scenes(seq, 3, h=6, w=8)
    png = seq / "frame-000001.color.png"
    Image.open(png).save(seq / "frame-000001.color.jpg", format="JPEG")
    png.unlink()  # frame 1 has only a JPEG; frames 0 and 2 PNGs
    K = [[8.0, 0, 3.5], [0, 8.0, 2.5], [0, 0, 1]]
    r = SevenScenesReader(seq, K=K)
    assert [tuple(f.rgb[3, 3]) for f in r][::2] == [(0, 60, 90), (60, 60, 90)]
    assert np.abs(r.frame(1).rgb.astype(int) - (30, 60, 90)).max() <= 3
    (seq / "frame-000001.color.jpg").unlink()
    with pytest.raises(ReaderError, match=r"frame 1: no colour file .*frame-000001\.color\.png"):
        SevenScenesReader(seq, K=K)


# ----------------------------------------------------------------------------------- TUM


def _quat_z(deg: float) -> tuple[float, float, float, float]:
    h = math.radians(deg) / 2
    return (0.0, 0.0, math.sin(h), math.cos(h))


def make_tum(root: Path, depth_t, rgb_t, gt, h: int = 6, w: int = 8) -> None:
    (root / "rgb").mkdir(parents=True)
    (root / "depth").mkdir()
    lines = ["# depth maps", "# file: 'x.bag'", "# timestamp filename"]
    for i, t in enumerate(depth_t):
        Image.fromarray(np.full((h, w), 5000 + 1000 * i, np.uint16)).save(
            root / "depth" / f"{t:.6f}.png"
        )
        lines.append(f"{t:.6f} depth/{t:.6f}.png")
    (root / "depth.txt").write_text("\n".join(lines) + "\n")
    lines = ["# color images"]
    for i, t in enumerate(rgb_t):
        Image.fromarray(np.full((h, w, 3), 10 * i, np.uint8)).save(root / "rgb" / f"{t:.6f}.png")
        lines.append(f"{t:.6f} rgb/{t:.6f}.png")
    (root / "rgb.txt").write_text("\n".join(lines) + "\n")
    lines = ["# ground truth trajectory", "# timestamp tx ty tz qx qy qz qw"]
    lines += [" ".join(f"{v:.6f}" for v in (t, *p, *q)) for t, p, q in gt]
    (root / "groundtruth.txt").write_text("\n".join(lines) + "\n")


TUM_K = [[8.0, 0, 3.5], [0, 8.0, 2.5], [0, 0, 1]]


def test_tum_association_interpolation_and_scale(tmp_path):
    root = tmp_path / "rgbd_dataset_freiburg1_xyz"
    depth_t = [1.000, 1.033, 1.066, 1.100, 1.500, 2.000]
    rgb_t = [0.990, 1.030, 1.075, 1.125, 1.505, 1.990]
    gt = [
        (1.000, (0.0, 0.0, 0.0), _quat_z(0)),
        (1.020, (0.0, 0.0, 0.0), _quat_z(0)),
        (1.040, (1.0, 2.0, 0.0), _quat_z(90)),
        (1.060, (1.0, 2.0, 0.0), _quat_z(90)),
        (1.070, (3.0, 2.0, 0.0), _quat_z(90)),
        (1.090, (5.0, 5.0, 5.0), _quat_z(0)),
        (1.115, (5.0, 5.0, 5.0), _quat_z(0)),
        # 1.500: no ground truth within 0.02 s; 2.000: mocap gap, nearest sample 0.01 s away
        (1.990, (7.0, 0.0, 0.0), _quat_z(30)),
        (2.500, (9.0, 0.0, 0.0), _quat_z(60)),
    ]
    make_tum(root, depth_t, rgb_t, gt)
    expected_warning = r"skipping 2 frame.*rgb image \(1\).*pose \(1\).*ids 3, 4"
    with pytest.warns(UserWarning, match=expected_warning):
        r = TumReader(root, K=TUM_K)
    assert len(r) == 4 and r.name == "rgbd_dataset_freiburg1_xyz"
    frames = list(r)
    assert [f.index for f in frames] == [0, 1, 2, 5]
    assert [f.timestamp for f in frames] == pytest.approx([1.000, 1.033, 1.066, 2.000])
    # depth png / 5000; rgb nearest in time: 0.990 -> image 0, 1.030 -> 1, 1.075 -> 2, 1.990 -> 5
    for f, di, ri in zip(frames, [0, 1, 2, 5], [0, 1, 2, 5], strict=True):
        np.testing.assert_array_equal(f.depth, np.float32(5000 + 1000 * di) / np.float32(5000))
        assert (f.rgb == 10 * ri).all()
    np.testing.assert_allclose(frames[0].T_wc, np.eye(4), atol=1e-12)
    # 1.033 lies 13/20 of the way from 1.020 to 1.040: 58.5 deg about z, t = 0.65 * (1, 2, 0)
    np.testing.assert_allclose(frames[1].T_wc[:3, :3], _rotz(58.5), atol=1e-5)
    np.testing.assert_allclose(frames[1].T_wc[:3, 3], [0.65, 1.3, 0.0], atol=1e-5)
    # 1.066 between 1.060 and 1.070: rotation constant, translation 0.6 of the way
    np.testing.assert_allclose(frames[2].T_wc[:3, :3], _rotz(90), atol=1e-5)
    np.testing.assert_allclose(frames[2].T_wc[:3, 3], [2.2, 2.0, 0.0], atol=1e-5)
    # mocap gap: nearest sample, not interpolated over 0.51 s
    np.testing.assert_allclose(frames[3].T_wc[:3, :3], _rotz(30), atol=1e-5)
    np.testing.assert_allclose(frames[3].T_wc[:3, 3], [7.0, 0.0, 0.0], atol=1e-5)


def test_tum_default_k_and_open_sequence(tmp_path):
    root = tmp_path / "tum"
    make_tum(
        root,
        [5.0],
        [5.001],
        [(4.995, (0, 0, 1), _quat_z(0)), (5.005, (0, 0, 1), _quat_z(0))],
        h=480,
        w=640,
    )
    r = open_sequence(root)
    assert isinstance(r, GravityAligned) and isinstance(r.source, TumReader)  # TUM: not z-up
    assert isinstance(open_sequence(root, gravity="off"), TumReader)
    np.testing.assert_array_equal(r.frame(0).K, [[525, 0, 319.5], [0, 525, 239.5], [0, 0, 1]])
    assert r.frame(0).depth[0, 0] == pytest.approx(1.0)
    assert TumReader(root, depth_scale=1000.0).frame(0).depth[0, 0] == 5.0  # 640x480: default K
    (root / "groundtruth.txt").unlink()
    with pytest.raises(ReaderError, match=r"groundtruth\.txt: file not found"):
        TumReader(root)


def test_tum_bad_lines_name_file_and_line(tmp_path):
    root = tmp_path / "tum"
    make_tum(root, [5.0], [5.0], [(5.0, (0, 0, 0), _quat_z(0))])
    (root / "groundtruth.txt").write_text("# c\n5.0 0 0 0 0 0 1\n")
    with pytest.raises(ReaderError, match=r"groundtruth\.txt: line 2: expected 8 fields"):
        TumReader(root, K=TUM_K)


def test_quaternion_helpers_hand_cases():
    np.testing.assert_allclose(quat_to_matrix(_quat_z(90)), _rotz(90), atol=1e-12)
    # 90 deg about x: y -> z
    s = math.sqrt(0.5)
    np.testing.assert_allclose(quat_to_matrix([s, 0, 0, s]) @ [0, 1, 0], [0, 0, 1], atol=1e-12)
    # slerp takes the short way even when q1 is given with the opposite sign
    q = slerp(_quat_z(0), -np.array(_quat_z(90)), 0.5)
    np.testing.assert_allclose(quat_to_matrix(q), _rotz(45), atol=1e-12)
    times = np.array([0.0, 0.02])
    poses = np.array([[0, 0, 0, *_quat_z(10)], [2, 0, 0, *_quat_z(50)]], dtype=np.float64)
    T = interpolate_pose(times, poses, 0.005, max_dt=0.02)
    np.testing.assert_allclose(T[:3, :3], _rotz(20), atol=1e-12)
    np.testing.assert_allclose(T[:3, 3], [0.5, 0, 0], atol=1e-12)
    assert interpolate_pose(times, poses, 0.05, max_dt=0.02) is None
