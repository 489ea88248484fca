"""Rerun recordings: write a stream to .rrd, read it back with rerun's own reader, compare."""

from __future__ import annotations

import sys
from collections import defaultdict

import numpy as np
import pytest
from rerun.chunk import RrdReader

from online3d.data.classes import SCANNET18
from online3d.viz.recording import IGNORE_CLASS_ID, StreamRecorder, class_ids, downsample_indices

K = np.array([[200.0, 0.0, 40.0], [0.0, 200.0, 30.0], [0.0, 0.0, 1.0]])


def pose(step: int) -> np.ndarray:
    a = 0.1 * step
    T = np.eye(4)
    T[:3, :3] = [[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]]
    T[:3, 3] = [0.5 * step, 1.0, 1.5]
    return T


def read_back(path) -> dict[str, dict[int, dict[str, list]]]:
    """entity -> step -> column -> value, from every non-static chunk of the file."""
    out: dict[str, dict[int, dict[str, list]]] = defaultdict(dict)
    for chunk in RrdReader(path).stream():
        if chunk.is_static:
            out[chunk.entity_path].setdefault(-1, {})
            continue
        batch = chunk.to_record_batch().to_pydict()
        for row, step in enumerate(batch["step"]):
            cols = out[chunk.entity_path].setdefault(step, {})
            for name, values in batch.items():
                if ":" in name:
                    cols[name] = values[row]
    return out


def write_stream(path, n_frames: int = 4, n_points: int = 5000, max_points: int = 1000) -> None:
    rng = np.random.default_rng(1)
    with StreamRecorder(path, max_points=max_points) as rec:
        for s in range(n_frames):
            rgb = rng.integers(0, 256, (60, 80, 3), dtype=np.uint8)
            depth = rng.uniform(0.5, 4.0, (60, 80)).astype(np.float32)
            sem = rng.integers(-1, 20, (60, 80))
            rec.log_frame(s, rgb, depth, K, pose(s), semantic_2d=sem)
            pts = np.random.default_rng(7).uniform(0, 5, (n_points, 3))
            labels = np.random.default_rng(8).integers(-1, 20, n_points)
            rec.log_scene(s, pts, labels)
            rec.log_boxes(
                s,
                [[0, 0, 0, 1, 1, 1], [1, 1, 0, 3, 2, 0.8]],
                [SCANNET18.index("chair"), SCANNET18.index("table")],
                [0.834, 0.5],
            )
            rec.log_metric(s, "latency_ms", 10.0 + s)
            rec.log_text(s, f"frame {s}")


def test_recording_reads_back_with_entities_steps_and_values(tmp_path):
    path = tmp_path / "sub" / "stream.rrd"
    write_stream(path)
    data = read_back(path)
    steps = {0, 1, 2, 3}
    for entity in (
        "/world/camera",
        "/world/camera/rgb",
        "/world/camera/depth",
        "/world/camera/semantic",
        "/world/scene",
        "/world/boxes",
        "/world/trajectory",
        "/metrics/latency_ms",
        "/log",
    ):
        assert set(data[entity]) == steps, entity
    assert -1 in data["/world"]  # static view coordinates + annotation context
    cam = data["/world/camera"][2]
    np.testing.assert_allclose(cam["Transform3D:translation"][0], pose(2)[:3, 3], atol=1e-6)
    # rerun stores 3x3 matrices column-major
    R = np.array(cam["Transform3D:mat3x3"][0]).reshape(3, 3).T
    np.testing.assert_allclose(R, pose(2)[:3, :3], atol=1e-6)
    np.testing.assert_allclose(np.array(cam["Pinhole:image_from_camera"][0]).reshape(3, 3).T, K)
    assert list(cam["Pinhole:resolution"][0]) == [80, 60]
    boxes = data["/world/boxes"][3]
    assert boxes["Boxes3D:labels"] == ["chair 0.83", "table 0.50"]
    assert boxes["Boxes3D:class_ids"] == [4, 6]  # SCANNET18 -> SCANNET20 ids
    np.testing.assert_allclose(boxes["Boxes3D:half_sizes"], [[0.5, 0.5, 0.5], [1.0, 0.5, 0.4]])
    np.testing.assert_allclose(boxes["Boxes3D:centers"], [[0.5, 0.5, 0.5], [2.0, 1.5, 0.4]])
    assert data["/metrics/latency_ms"][3]["Scalars:scalars"] == [13.0]
    assert data["/log"][1]["TextLog:text"] == ["frame 1"]
    assert len(data["/world/trajectory"][3]["LineStrips3D:strips"][0]) == 4  # 4 centres so far


def test_scene_downsampled_deterministically_to_max_points(tmp_path):
    write_stream(tmp_path / "a.rrd", n_frames=1)
    write_stream(tmp_path / "b.rrd", n_frames=1)
    a = read_back(tmp_path / "a.rrd")["/world/scene"][0]
    b = read_back(tmp_path / "b.rrd")["/world/scene"][0]
    pos = np.array(a["Points3D:positions"])
    assert pos.shape == (1000, 3)
    np.testing.assert_array_equal(pos, np.array(b["Points3D:positions"]))
    full = np.random.default_rng(7).uniform(0, 5, (5000, 3)).astype(np.float32)
    labels = np.random.default_rng(8).integers(-1, 20, 5000)
    keep = downsample_indices(5000, 1000)
    np.testing.assert_array_equal(pos, full[keep])  # a subset of the input, in input order
    assert a["Points3D:class_ids"] == class_ids(labels[keep]).tolist()
    # small clouds are kept whole
    write_stream(tmp_path / "c.rrd", n_frames=1, n_points=300)
    assert len(read_back(tmp_path / "c.rrd")["/world/scene"][0]["Points3D:positions"]) == 300


def test_file_grows_with_more_frames(tmp_path):
    write_stream(tmp_path / "two.rrd", n_frames=2)
    write_stream(tmp_path / "six.rrd", n_frames=6)
    two, six = (tmp_path / "two.rrd").read_bytes(), (tmp_path / "six.rrd").read_bytes()
    assert two[:4] == six[:4] == b"RRF2"  # rerun's file magic
    assert len(six) > len(two) + 3 * 60 * 80 * 4  # at least the extra depth images


def test_class_ids_and_downsample_indices():
    np.testing.assert_array_equal(
        class_ids(np.array([[-1, 0], [19, 20]])), [[IGNORE_CLASS_ID, 0], [19, IGNORE_CLASS_ID]]
    )
    assert downsample_indices(10, 10) is None
    idx = downsample_indices(1000, 100, seed=3)
    assert len(idx) == 100 and len(np.unique(idx)) == 100 and np.all(np.diff(idx) > 0)
    np.testing.assert_array_equal(idx, downsample_indices(1000, 100, seed=3))


def test_errors(tmp_path, monkeypatch):
    rec = StreamRecorder(tmp_path / "e.rrd")
    rgb = np.zeros((6, 8, 3), np.uint8)
    with pytest.raises(ValueError, match="depth"):
        rec.log_frame(0, rgb, np.zeros((6, 7), np.float32), K, np.eye(4))
    with pytest.raises(ValueError, match="not finite"):
        rec.log_frame(0, rgb, np.zeros((6, 8), np.float32), K, np.full((4, 4), np.nan))
    with pytest.raises(ValueError, match="SCANNET18"):
        rec.log_boxes(0, [[0, 0, 0, 1, 1, 1]], [18])
    with pytest.raises(ValueError, match="labels"):
        rec.log_scene(0, np.zeros((5, 3)), np.zeros(4))
    rec.close()
    rec.close()  # idempotent
    with pytest.raises(RuntimeError, match="closed"):
        rec.log_text(1, "late")
    monkeypatch.setitem(sys.modules, "rerun", None)  # import rerun now fails
    with pytest.raises(ImportError, match="rerun SDK"):
        StreamRecorder(tmp_path / "none.rrd")


def test_instances_read_back_coloured_by_id_with_labelled_boxes(tmp_path):
    from online3d.data.classes import IGNORE_COLOR, colorize_instances

    path = tmp_path / "inst.rrd"
    pts = np.array([[0.1, 0.1, 0.1], [0.2, 0.2, 0.2], [2.0, 1.5, 0.2], [4.0, 4.0, 4.0]])
    ids = np.array([0, 0, 1, -1])
    boxes = np.array([[0, 0, 0, 1, 1, 1], [1, 1, 0, 3, 2, 0.8]], dtype=float)
    with StreamRecorder(path) as rec:
        rec.log_instances(2, pts, ids, boxes, [SCANNET18.index("chair"), 6], [0.834, 0.5])
        with pytest.raises(ValueError, match="2 boxes"):
            rec.log_instances(3, pts, np.array([0, 2, 1, -1]), boxes, [0, 0], [0.5, 0.5])
    data = read_back(path)
    cloud = data["/world/instances"][2]
    colors = np.array(cloud["Points3D:colors"], dtype=np.uint32)
    want = colorize_instances(ids).astype(np.uint32)
    packed = (want[:, 0] << 24) | (want[:, 1] << 16) | (want[:, 2] << 8) | 255
    assert colors.tolist() == packed.tolist()  # one colour per instance, grey for none
    assert tuple(colorize_instances(np.array([-1]))[0]) == tuple(IGNORE_COLOR)
    labels = data["/world/instances/boxes"][2]["Boxes3D:labels"]
    assert labels == ["#0 chair 0.83", f"#1 {SCANNET18[6]} 0.50"]


def test_instance_colours_are_stable_and_distinct():
    from online3d.data.classes import colorize_instances

    c = colorize_instances(np.arange(40))
    assert len({tuple(x) for x in c}) == 40
    assert np.array_equal(colorize_instances(np.array([5, 3, 5])), c[[5, 3, 5]])
