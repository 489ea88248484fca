"""Frame validation and camera geometry (back-projection / projection round trip)."""

from __future__ import annotations

import numpy as np
import pytest

from online3d.data.frame import Frame, InvalidFrameError
from online3d.geometry.camera import backproject_depth, invert_rigid, project_points


def make(**kw) -> Frame:
    h, w = 6, 8
    base = dict(
        rgb=np.zeros((h, w, 3), np.uint8),
        depth=np.ones((h, w), np.float32),
        K=np.array([[10.0, 0, 3.5], [0, 10.0, 2.5], [0, 0, 1]]),
        T_wc=np.eye(4),
        index=7,
        source="scene_x",
    )
    base.update(kw)
    return Frame(**base)


def rot(axis: np.ndarray, angle: float) -> np.ndarray:
    axis = axis / np.linalg.norm(axis)
    Kx = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * Kx + (1 - np.cos(angle)) * Kx @ Kx


def test_bad_depth_is_masked_not_fatal():
    d = np.ones((6, 8), np.float32)
    d[0, 0], d[1, 1], d[2, 2] = np.nan, -1.0, np.inf
    f = make(depth=d)
    assert f.depth[0, 0] == 0 and f.depth[1, 1] == 0 and f.depth[2, 2] == 0
    assert f.valid_mask.sum() == 6 * 8 - 3


@pytest.mark.parametrize(
    "field,value,words",
    [
        ("rgb", np.zeros((6, 7, 3), np.uint8), "rgb"),
        ("rgb", np.zeros((6, 8, 3), np.float32), "uint8"),
        ("depth", np.ones((6, 8), np.uint16), "metres"),
        ("K", np.array([[0.0, 0, 3.5], [0, 10, 2.5], [0, 0, 1]]), "focal"),
        ("K", np.eye(2), "3x3"),
        ("K", np.array([[10.0, 0, 400], [0, 10, 2.5], [0, 0, 1]]), "principal point"),
        ("semantic", np.zeros((5, 8), np.int64), "semantic"),
    ],
)
def test_invalid_fields_name_frame_and_field(field, value, words):
    with pytest.raises(InvalidFrameError) as e:
        make(**{field: value})
    msg = str(e.value)
    assert "scene_x#7" in msg and f"'{field}'" in msg and words in msg


def test_pose_drift_is_reorthonormalised_and_large_error_rejected():
    T = np.eye(4)
    T[:3, :3] = rot(np.array([1.0, 2, 3]), 0.7) * (1 + 1e-4)  # small scale drift
    T[:3, 3] = (1, 2, 3)
    f = make(T_wc=T)
    R = f.T_wc[:3, :3]
    assert np.allclose(R.T @ R, np.eye(3), atol=1e-12) and np.linalg.det(R) > 0
    assert np.allclose(R, rot(np.array([1.0, 2, 3]), 0.7), atol=1e-3)
    bad = T.copy()
    bad[:3, :3] *= 1.5
    with pytest.raises(InvalidFrameError, match="not rigid"):
        make(T_wc=bad)
    nan = T.copy()
    nan[0, 3] = np.nan
    with pytest.raises(InvalidFrameError, match="non-finite"):
        make(T_wc=nan)
    mirror = np.diag([1.0, 1, -1, 1])
    with pytest.raises(InvalidFrameError, match="det"):
        make(T_wc=mirror)


def test_backprojection_projection_round_trip():
    rng = np.random.default_rng(0)
    h, w = 30, 40
    K = np.array([[35.0, 0, 19.5], [0, 36.0, 14.5], [0, 0, 1]])
    T = np.eye(4)
    T[:3, :3] = rot(rng.normal(size=3), 1.1)
    T[:3, 3] = rng.normal(size=3)
    depth = rng.uniform(0.5, 4.0, size=(h, w)).astype(np.float32)
    depth[rng.random((h, w)) < 0.2] = 0
    pts, pix = backproject_depth(depth, K, T)
    assert len(pts) == (depth > 0).sum()
    uv, z = project_points(pts, K, T)
    assert np.allclose(uv[:, 0], pix[:, 1], atol=1e-3) and np.allclose(
        uv[:, 1], pix[:, 0], atol=1e-3
    )
    assert np.allclose(z, depth[pix[:, 0], pix[:, 1]], atol=1e-4)
    assert np.allclose(invert_rigid(T) @ T, np.eye(4), atol=1e-12)
