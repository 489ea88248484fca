"""Pinhole camera geometry: back-projection, projection and rigid transforms.

Camera frame: x right, y down, z forward (OpenCV / ScanNet). Pixel (u, v) has its centre at
integer coordinates: pixel column ``u`` of row ``v`` sees the ray through
``K^-1 [u, v, 1]``.
"""

from __future__ import annotations

import numpy as np

from online3d.data.frame import Frame


def transform_points(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a 4x4 rigid transform.

    Args:
        T: (4, 4) transform.
        points: (N, 3) points.

    Returns:
        (N, 3) transformed points, dtype of ``points``.
    """
    points = np.asarray(points)
    return (points @ T[:3, :3].T + T[:3, 3]).astype(points.dtype, copy=False)


def invert_rigid(T: np.ndarray) -> np.ndarray:
    """Inverse of a 4x4 rigid transform (exact, without a general matrix inverse)."""
    R = T[:3, :3]
    out = np.eye(4, dtype=T.dtype)
    out[:3, :3] = R.T
    out[:3, 3] = -R.T @ T[:3, 3]
    return out


def pixel_grid(height: int, width: int) -> tuple[np.ndarray, np.ndarray]:
    """(H, W) float32 arrays of pixel column u and row v."""
    v, u = np.mgrid[0:height, 0:width].astype(np.float32)
    return u, v


def backproject_depth(
    depth: np.ndarray, K: np.ndarray, T_wc: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Lift a depth image to 3D points.

    Args:
        depth: (H, W) float32 metres, 0 = invalid.
        K: (3, 3) intrinsics.
        T_wc: optional (4, 4) camera-to-world; without it points stay in camera coordinates.

    Returns:
        points: (N, 3) float32, world metres (camera metres without ``T_wc``), one per valid
            pixel in row-major order.
        pixels: (N, 2) int64 (v, u) row / column of each point.
    """
    v, u = np.nonzero(depth > 0)
    z = depth[v, u].astype(np.float64)
    x = (u - K[0, 2]) * z / K[0, 0]
    y = (v - K[1, 2]) * z / K[1, 1]
    pts = np.stack([x, y, z], axis=1)
    if T_wc is not None:
        pts = pts @ T_wc[:3, :3].T + T_wc[:3, 3]
    return pts.astype(np.float32), np.stack([v, u], axis=1)


def backproject_frame(frame: Frame) -> tuple[np.ndarray, np.ndarray]:
    """Valid pixels of a frame as world points; see :func:`backproject_depth`."""
    return backproject_depth(frame.depth, frame.K, frame.T_wc)


def project_points(
    points_w: np.ndarray, K: np.ndarray, T_wc: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Project world points into a camera.

    Args:
        points_w: (N, 3) world metres.
        K: (3, 3) intrinsics.
        T_wc: (4, 4) camera-to-world pose of the camera.

    Returns:
        uv: (N, 2) float64 pixel coordinates (u = column, v = row).
        z: (N,) float64 depth along the optical axis (metres; <= 0 means behind the camera).
    """
    T_cw = invert_rigid(np.asarray(T_wc, dtype=np.float64))
    pc = np.asarray(points_w, dtype=np.float64) @ T_cw[:3, :3].T + T_cw[:3, 3]
    z = pc[:, 2]
    safe = np.where(np.abs(z) > 1e-12, z, 1e-12)
    u = K[0, 0] * pc[:, 0] / safe + K[0, 2]
    v = K[1, 1] * pc[:, 1] / safe + K[1, 2]
    return np.stack([u, v], axis=1), z


def in_image(uv: np.ndarray, z: np.ndarray, height: int, width: int) -> np.ndarray:
    """(N,) bool: in front of the camera and inside the image (pixel centres +- 0.5)."""
    return (
        (z > 0)
        & (uv[:, 0] >= -0.5)
        & (uv[:, 0] < width - 0.5)
        & (uv[:, 1] >= -0.5)
        & (uv[:, 1] < height - 0.5)
    )


def depth_reprojection_error(src: Frame, dst: Frame, max_points: int = 20000) -> np.ndarray:
    """Per-point depth disagreement of ``src`` back-projected into ``dst``.

    Points of ``src`` that land on a valid pixel of ``dst`` are compared with the depth
    measured there. Used to check poses: consistent frames agree to a few centimetres.

    Returns:
        (M,) float64 absolute depth differences, metres.
    """
    pts, _ = backproject_frame(src)
    if len(pts) > max_points:
        pts = pts[np.linspace(0, len(pts) - 1, max_points).astype(np.int64)]
    uv, z = project_points(pts, dst.K, dst.T_wc)
    ok = in_image(uv, z, dst.height, dst.width)
    ui = np.rint(uv[ok, 0]).astype(np.int64)
    vi = np.rint(uv[ok, 1]).astype(np.int64)
    d = dst.depth[vi, ui].astype(np.float64)
    has = d > 0
    return np.abs(d[has] - z[ok][has])
