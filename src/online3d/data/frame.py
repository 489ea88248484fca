"""The posed RGB-D frame: the one input type of online3d.

Conventions (DESIGN.md section 6): world frame z-up, metres; ``T_wc`` is the 4x4
camera-to-world transform; ``K`` is the 3x3 pinhole matrix of the depth camera; the
colour image is registered to the depth image (same resolution, same ``K``); depth is
float32 metres with 0 meaning "no measurement". Camera frame: x right, y down, z forward
(OpenCV / ScanNet convention).

Every ``Frame`` is validated when it is built: a ``Frame`` that exists is usable. Problems
that a real sensor produces all the time (NaN, negative or infinite depth) are masked to 0;
problems that make the frame meaningless (wrong shapes, a broken pose or intrinsics) raise
:class:`InvalidFrameError`, whose message names the frame and the field.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

IGNORE_LABEL = -1
"""Semantic label value of pixels / points without a label (unannotated or unmapped)."""

# A pose whose rotation block is this far from orthonormal (Frobenius norm of R^T R - I)
# is re-orthonormalised silently; anything beyond ROTATION_REJECT is rejected.
ROTATION_TOLERANCE = 1e-6
ROTATION_REJECT = 1e-2


class InvalidFrameError(ValueError):
    """A frame that cannot be used; the message says which frame, which field and why."""


@dataclass(frozen=True, eq=False)
class Frame:
    """One posed RGB-D frame.

    Attributes:
        rgb: (H, W, 3) uint8 RGB, registered to the depth image.
        depth: (H, W) float32 metres; 0 = invalid.
        K: (3, 3) float64 pinhole intrinsics of the depth camera (pixels).
        T_wc: (4, 4) float64 camera-to-world rigid transform (metres).
        index: frame number in its source sequence.
        semantic: optional (H, W) int64 class ids in the ScanNet-20 train set
            (0..19, see :mod:`online3d.data.classes`); ``IGNORE_LABEL`` where unlabelled.
        instance: optional (H, W) int32 instance ids, unique within a scene; 0 = none.
        source: where the frame came from (scene name or path), used in messages.
        timestamp: seconds, where the source has them (TUM); otherwise ``float(index)``.
    """

    rgb: np.ndarray
    depth: np.ndarray
    K: np.ndarray
    T_wc: np.ndarray
    index: int = 0
    semantic: np.ndarray | None = None
    instance: np.ndarray | None = None
    source: str = ""
    timestamp: float | None = field(default=None)

    def __post_init__(self) -> None:
        for name, value in _validated_fields(self).items():
            object.__setattr__(self, name, value)

    @property
    def name(self) -> str:
        """Human-readable identifier used in messages: ``source#index``."""
        return f"{self.source or 'frame'}#{self.index}"

    @property
    def height(self) -> int:
        return int(self.depth.shape[0])

    @property
    def width(self) -> int:
        return int(self.depth.shape[1])

    @property
    def valid_mask(self) -> np.ndarray:
        """(H, W) bool: pixels with a depth measurement."""
        return self.depth > 0

    def with_(self, **changes: object) -> Frame:
        """A validated copy with some fields replaced."""
        return replace(self, **changes)


def _fail(frame: Frame, field_name: str, why: str) -> InvalidFrameError:
    return InvalidFrameError(f"frame {frame.name}: field '{field_name}': {why}")


def _validated_fields(frame: Frame) -> dict[str, object]:
    out: dict[str, object] = {}
    depth = np.asarray(frame.depth)
    if depth.ndim == 3 and depth.shape[-1] == 1:
        depth = depth[..., 0]
    if depth.ndim != 2 or depth.shape[0] < 2 or depth.shape[1] < 2:
        raise _fail(frame, "depth", f"expected shape (H, W), got {depth.shape}")
    if not (np.issubdtype(depth.dtype, np.floating) or np.issubdtype(depth.dtype, np.integer)):
        raise _fail(frame, "depth", f"expected float32 metres, got dtype {depth.dtype}")
    if np.issubdtype(depth.dtype, np.integer):
        raise _fail(
            frame,
            "depth",
            f"got integer dtype {depth.dtype}; convert raw sensor units to float32 metres "
            "first (e.g. depth_mm / 1000)",
        )
    depth = depth.astype(np.float32, copy=True)
    bad = ~np.isfinite(depth) | (depth < 0)
    depth[bad] = 0.0
    out["depth"] = depth
    h, w = depth.shape

    rgb = np.asarray(frame.rgb)
    if rgb.shape != (h, w, 3):
        raise _fail(frame, "rgb", f"expected shape ({h}, {w}, 3) to match depth, got {rgb.shape}")
    if rgb.dtype != np.uint8:
        raise _fail(frame, "rgb", f"expected dtype uint8, got {rgb.dtype}")
    out["rgb"] = np.ascontiguousarray(rgb)

    out["K"] = _validated_intrinsics(frame, np.asarray(frame.K), h, w)
    out["T_wc"] = validated_pose(np.asarray(frame.T_wc), frame.name)

    if frame.semantic is not None:
        sem = np.asarray(frame.semantic)
        if sem.shape != (h, w):
            raise _fail(frame, "semantic", f"expected shape ({h}, {w}), got {sem.shape}")
        if not np.issubdtype(sem.dtype, np.integer):
            raise _fail(frame, "semantic", f"expected an integer dtype, got {sem.dtype}")
        out["semantic"] = sem.astype(np.int64, copy=False)
    if frame.instance is not None:
        ins = np.asarray(frame.instance)
        if ins.shape != (h, w):
            raise _fail(frame, "instance", f"expected shape ({h}, {w}), got {ins.shape}")
        if not np.issubdtype(ins.dtype, np.integer):
            raise _fail(frame, "instance", f"expected an integer dtype, got {ins.dtype}")
        out["instance"] = ins.astype(np.int32, copy=False)
    if frame.timestamp is None:
        out["timestamp"] = float(frame.index)
    return out


def _validated_intrinsics(frame: Frame, K: np.ndarray, h: int, w: int) -> np.ndarray:
    if K.shape == (4, 4):
        K = K[:3, :3]
    if K.shape != (3, 3):
        raise _fail(frame, "K", f"expected a 3x3 (or ScanNet 4x4) matrix, got shape {K.shape}")
    K = K.astype(np.float64, copy=True)
    if not np.all(np.isfinite(K)):
        raise _fail(frame, "K", "contains non-finite values")
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    if fx <= 0 or fy <= 0:
        raise _fail(frame, "K", f"focal lengths must be positive, got fx={fx}, fy={fy}")
    if abs(K[1, 0]) > 1e-9 or abs(K[2, 0]) > 1e-9 or abs(K[2, 1]) > 1e-9 or abs(K[2, 2] - 1) > 1e-9:
        raise _fail(frame, "K", f"not a pinhole matrix [[fx,s,cx],[0,fy,cy],[0,0,1]]: {K.tolist()}")
    if not (-w <= cx <= 2 * w and -h <= cy <= 2 * h):
        raise _fail(
            frame,
            "K",
            f"principal point ({cx:.1f}, {cy:.1f}) is far outside the {w}x{h} image; "
            "are the intrinsics for another resolution?",
        )
    return K


def validated_pose(T: np.ndarray, where: str = "pose") -> np.ndarray:
    """Check a 4x4 camera-to-world matrix; re-orthonormalise small rotation drift.

    Args:
        T: (4, 4) candidate rigid transform.
        where: name used in error messages.

    Returns:
        (4, 4) float64 rigid transform with an exactly orthonormal rotation (det +1).

    Raises:
        InvalidFrameError: non-finite entries, a bottom row other than [0, 0, 0, 1], or a
            rotation block further than ``ROTATION_REJECT`` from orthonormal.
    """
    if T.shape != (4, 4):
        raise InvalidFrameError(
            f"frame {where}: field 'T_wc': expected shape (4, 4), got {T.shape}"
        )
    T = T.astype(np.float64, copy=True)
    if not np.all(np.isfinite(T)):
        raise InvalidFrameError(
            f"frame {where}: field 'T_wc': contains non-finite values (tracking lost?)"
        )
    if np.abs(T[3] - np.array([0.0, 0.0, 0.0, 1.0])).max() > 1e-6:
        raise InvalidFrameError(
            f"frame {where}: field 'T_wc': bottom row must be [0, 0, 0, 1], got {T[3].tolist()}"
        )
    R = T[:3, :3]
    err = float(np.linalg.norm(R.T @ R - np.eye(3)))
    det = float(np.linalg.det(R))
    if err > ROTATION_REJECT or det <= 0:
        raise InvalidFrameError(
            f"frame {where}: field 'T_wc': rotation is not rigid "
            f"(|R^T R - I| = {err:.3g}, det = {det:.3g}); expected a camera-to-world pose"
        )
    if err > ROTATION_TOLERANCE:
        u, _, vt = np.linalg.svd(R)
        R = u @ vt
        if np.linalg.det(R) < 0:
            u[:, -1] *= -1
            R = u @ vt
        T[:3, :3] = R
    T[3] = (0.0, 0.0, 0.0, 1.0)
    return T
