"""Gravity alignment: the up estimate on SynthRooms scans under world rotations, on the real
fixture, the GravityAligned wrapper and open_sequence's gravity policy."""

from __future__ import annotations

import math
import warnings
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from online3d.data.frame import Frame
from online3d.data.readers import (
    GravityAligned,
    ScanNetExportReader,
    SensReader,
    SevenScenesReader,
    gravity_enabled,
    open_sequence,
    write_sens,
)
from online3d.data.readers.common import Reader
from online3d.data.synth.generate import SynthConfig, generate_dataset
from online3d.geometry.camera import backproject_frame, invert_rigid, transform_points
from online3d.geometry.gravity import (
    METHOD_NORMALS,
    METHOD_PRIOR,
    alignment_transform,
    angle_deg,
    camera_up_prior,
    estimate_gravity,
    rotation_to_z,
)

REAL = Path(__file__).resolve().parents[1] / "fixtures" / "slambook_dining"
Z = np.array([0.0, 0.0, 1.0])
MAX_ERR_DEG = 2.0


def _rot(axis: str, deg: float) -> np.ndarray:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    i, j = {"x": (1, 2), "y": (2, 0), "z": (0, 1)}[axis]
    R = np.eye(3)
    R[i, i], R[i, j], R[j, i], R[j, j] = c, -s, s, c
    return R


def _random_rotation(seed: int) -> np.ndarray:
    q, r = np.linalg.qr(np.random.default_rng(seed).normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    return q * np.sign(np.linalg.det(q))


def _rigid(R: np.ndarray, t=(0.0, 0.0, 0.0)) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


@pytest.fixture(scope="module")
def synth_scans(tmp_path_factory) -> list[Path]:
    """Two small SynthRooms scans (8 frames at 80x60) written by the project's generator; their
    world is z-up with the floor at z = 0."""
    out = tmp_path_factory.mktemp("synth")
    cfg = SynthConfig(frames=8, width=80, height=60, point_spacing=0.25)
    return generate_dataset(out, scenes=2, seed=3, config=cfg, progress=False)


@pytest.fixture(scope="module")
def synth_frames(synth_scans) -> list[list[Frame]]:
    return [list(ScanNetExportReader(p, load_labels=False)) for p in synth_scans]


def _world_cases(frames: list[Frame]) -> dict[str, np.ndarray]:
    """World re-expressions W (original z-up world -> new world) to test under."""
    return {
        "identity": np.eye(4),
        "first-camera (7-Scenes style)": invert_rigid(frames[0].T_wc),
        "x+90": _rigid(_rot("x", 90.0), (0.3, -1.0, 2.0)),
        "y-90": _rigid(_rot("y", -90.0)),
        "random-7": _rigid(_random_rotation(7), (5.0, 1.0, -3.0)),
        "random-11": _rigid(_random_rotation(11), (-2.0, 4.0, 0.5)),
        "upside-down-ish": _rigid(_rot("x", 170.0) @ _rot("z", 30.0)),
    }


def _assert_floor_at_zero(A: np.ndarray, frames: list[Frame], tol: float = 0.05) -> None:
    """A (original world -> aligned world) puts the original floor (z = 0) at z ~ 0 under the
    cameras (where the scan sees it)."""
    for f in frames[:: max(1, len(frames) // 3)]:
        x, y = f.T_wc[0, 3], f.T_wc[1, 3]
        z = transform_points(A, np.array([[x, y, 0.0]]))[0, 2]
        assert abs(z) < tol, f"floor below camera {f.index} lands at z = {z:.3f} m"


def test_synthrooms_up_under_world_rotations(synth_frames):
    errors = {}
    for s, frames in enumerate(synth_frames):
        for name, W in _world_cases(frames).items():
            moved = [f.with_(T_wc=W @ f.T_wc) for f in frames]
            est = estimate_gravity(moved)
            true_up = W[:3, :3] @ Z
            err = angle_deg(est.up, true_up)
            errors[(s, name)] = err
            assert est.method == METHOD_NORMALS, (s, name, est.note)
            assert err < MAX_ERR_DEG, f"scene {s}, world {name}: up off by {err:.2f} deg"
            A = est.T_align @ W  # original (z-up) world -> aligned world
            assert angle_deg(A[:3, :3] @ Z, Z) < MAX_ERR_DEG
            assert est.floor_height is not None
            _assert_floor_at_zero(A, frames)
            assert est.support > 500 and est.horizontal > 50 and est.vertical > 50
            assert 5.0 < est.prior_angle_deg < 40.0  # the cameras look down: the prior alone is off
            np.testing.assert_allclose(
                angle_deg(est.prior, true_up), angle_deg(camera_up_prior(
                    [f.T_wc for f in moved]), true_up), atol=1e-9)  # fmt: skip
    # the estimate does not depend on how the world is expressed
    for s in range(len(synth_frames)):
        assert (
            max(v for (k, _), v in errors.items() if k == s)
            - min(v for (k, _), v in errors.items() if k == s)
            < 0.05
        )


def test_identity_when_already_z_up(synth_frames):
    for frames in synth_frames:
        est = estimate_gravity(frames)
        R, t = est.T_align[:3, :3], est.T_align[:3, 3]
        assert np.abs(R - np.eye(3)).max() < math.radians(MAX_ERR_DEG)
        assert abs(t[0]) < 1e-12 and abs(t[1]) < 1e-12 and abs(t[2]) < 0.05  # floor at z = 0
        assert angle_deg(est.up, Z) < MAX_ERR_DEG
        flat = estimate_gravity(frames, level_floor=False)
        np.testing.assert_allclose(flat.T_align[:3, 3], 0.0)
        assert flat.floor_height is None


def _plane_normal(frame: Frame, rows: tuple[int, int], cols: tuple[int, int]) -> np.ndarray:
    """Least-squares plane normal (and offset) of the world points in a pixel window."""
    pts, pix = backproject_frame(frame)
    m = (pix[:, 0] >= rows[0]) & (pix[:, 0] < rows[1]) & (pix[:, 1] >= cols[0])
    m &= pix[:, 1] < cols[1]
    P = pts[m].astype(np.float64)
    c = P.mean(axis=0)
    _, vecs = np.linalg.eigh(np.cov((P - c).T))
    n = vecs[:, 0]
    assert np.abs((P - c) @ n).std() < 0.02, "the hand-picked window is not planar"
    return np.append(n, -(c @ n))


def test_real_fixture_up_is_the_carpet_normal():
    # slambook_dining's world is its first camera's (y down), the camera pitched down: the
    # carpet, picked by hand in frames 2 and 4 (bottom centre of the image), gives the truth
    r = ScanNetExportReader(REAL, load_labels=False)
    est = estimate_gravity(r)
    assert est.method == METHOD_NORMALS and est.frames == 5
    for i, rows, cols in [(4, (400, 470), (260, 420)), (2, (400, 470), (250, 400))]:
        plane = _plane_normal(r.frame(i), rows, cols)
        n = plane[:3] if plane[:3] @ est.up > 0 else -plane[:3]
        assert angle_deg(n, est.up) < 2.5, f"frame {i}: carpet normal vs estimate"
        height = -plane[3] if plane[:3] @ est.up > 0 else plane[3]
        assert est.floor_height is not None and abs(est.floor_height - height) < 0.1
    # not just the prior: the cameras' -y axes point ~16 deg away from the carpet normal
    first = -r.frame(0).T_wc[:3, 1]
    assert 10.0 < angle_deg(est.up, first) < 25.0
    assert 10.0 < est.prior_angle_deg < 25.0
    # every single frame agrees with the 5-frame estimate
    for i in range(len(r)):
        assert angle_deg(estimate_gravity([r.frame(i)]).up, est.up) < MAX_ERR_DEG
    # aligned, the floor lies at z = 0 and the cameras about 1.4 m above it
    heights = [(est.T_align @ r.frame(i).T_wc)[2, 3] for i in range(len(r))]
    assert all(1.1 < h < 1.7 for h in heights), heights
    # ScanNet layout, so auto leaves it unaligned, but says the world does not look z-up
    with pytest.warns(UserWarning, match=r"does not look z-up.*gravity='on'"):
        assert isinstance(open_sequence(REAL, load_labels=False), ScanNetExportReader)
    on = open_sequence(REAL, gravity="on", load_labels=False)
    np.testing.assert_allclose(on.T_align, est.T_align)


def test_falls_back_to_the_camera_prior_without_surfaces(synth_frames):
    frames = [f.with_(depth=np.zeros_like(f.depth)) for f in synth_frames[0][:3]]
    W = _rigid(_rot("x", 90.0))
    moved = [f.with_(T_wc=W @ f.T_wc) for f in frames]
    est = estimate_gravity(moved)
    assert est.method == METHOD_PRIOR and est.fallback
    assert "camera prior used" in est.note and "0 usable surface normals" in est.note
    np.testing.assert_allclose(est.up, camera_up_prior([f.T_wc for f in moved]))
    np.testing.assert_allclose(est.T_align[:3, 3], 0.0)
    assert angle_deg(est.T_align[:3, :3] @ est.up, Z) < 1e-6
    with pytest.raises(ValueError, match="no frame"):
        estimate_gravity([])
    with pytest.raises(ValueError, match="max_frames"):
        estimate_gravity(frames, max_frames=0)


def test_rotation_to_z_and_alignment_transform():
    rng = np.random.default_rng(0)
    for u in [*rng.normal(size=(20, 3)), Z, -Z, np.array([1e-9, 0.0, -1.0])]:
        R = rotation_to_z(u)
        np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
        assert np.linalg.det(R) == pytest.approx(1.0)
        np.testing.assert_allclose(R @ (u / np.linalg.norm(u)), Z, atol=1e-9)
    # the smallest rotation: the rotation axis is perpendicular to both up and z
    u = np.array([0.0, -1.0, 0.0])
    np.testing.assert_allclose(rotation_to_z(u), _rot("x", -90.0), atol=1e-12)
    T = alignment_transform(u, floor_height=-1.25)
    np.testing.assert_allclose(T[:3, 3], [0.0, 0.0, 1.25])
    with pytest.raises(ValueError, match="non-zero"):
        rotation_to_z(np.zeros(3))


# ----------------------------------------------------------------------------- the wrapper


class _CountingReader(Reader):
    """A reader over frames in memory that counts loads (to check laziness)."""

    def __init__(self, frames: list[Frame]) -> None:
        self._frames, self.loads, self.name = frames, 0, "counting"
        self.frame_ids = [f.index for f in frames]

    def __len__(self) -> int:
        return len(self._frames)

    def _load(self, i: int) -> Frame:
        self.loads += 1
        return self._frames[i]


def test_wrapper_transforms_poses_and_points(synth_frames):
    W = invert_rigid(synth_frames[1][0].T_wc)  # first-camera world: y down
    frames = [f.with_(T_wc=W @ f.T_wc) for f in synth_frames[1]]
    src = _CountingReader(frames)
    aligned = GravityAligned(src, frames=3)
    assert src.loads == 3  # only the first 3 frames were read to estimate
    assert aligned.estimate is not None and aligned.estimate.frames == 3
    np.testing.assert_array_equal(aligned.T_align, aligned.estimate.T_align)
    assert len(aligned) == len(frames) and aligned.name == "counting"
    assert aligned.frame_ids == src.frame_ids  # forwarded to the wrapped reader
    for orig, got in zip(frames, aligned, strict=True):
        np.testing.assert_allclose(got.T_wc, aligned.T_align @ orig.T_wc, atol=1e-12)
        np.testing.assert_array_equal(got.depth, orig.depth)
        np.testing.assert_array_equal(got.rgb, orig.rgb)
        pts_aligned, _ = backproject_frame(got)
        pts_orig, _ = backproject_frame(orig)
        np.testing.assert_allclose(
            pts_aligned, transform_points(aligned.T_align, pts_orig), atol=1e-4
        )
    assert src.loads == 3 + len(frames)  # iterating re-reads; nothing was cached
    np.testing.assert_allclose(aligned.pose(2), aligned.T_align @ frames[2].T_wc, atol=1e-12)
    # the aligned world is the original z-up one up to a turn about z (and the floor shift)
    A = aligned.T_align @ W
    assert angle_deg(A[:3, :3] @ Z, Z) < MAX_ERR_DEG
    np.testing.assert_allclose(aligned.frame(-1).T_wc, aligned.T_align @ frames[-1].T_wc)


def test_wrapper_on_one_pass_iterators_lists_and_given_transforms(synth_frames):
    frames = synth_frames[0]
    it = GravityAligned(iter(frames), frames=4)
    ref = GravityAligned(list(frames), frames=4)
    np.testing.assert_allclose(it.T_align, ref.T_align)
    got = list(it)
    assert [f.index for f in got] == [f.index for f in frames]
    for g, f in zip(got, frames, strict=True):
        np.testing.assert_allclose(g.T_wc, it.T_align @ f.T_wc)
    with pytest.raises(RuntimeError, match="only once"):
        list(it)
    assert len(list(ref)) == len(frames) == len(ref)  # a list is re-iterable
    T = _rigid(_rot("x", 90.0), (0.0, 0.0, 1.0))
    given = GravityAligned(iter(frames), T_align=T)
    assert given.estimate is None
    np.testing.assert_allclose(next(iter(given)).T_wc, T @ frames[0].T_wc)
    with pytest.raises(ValueError, match="rigid"):
        GravityAligned(frames, T_align=np.diag([2.0, 1.0, 1.0, 1.0]))
    with pytest.raises(ValueError, match="frames must be"):
        GravityAligned(frames, frames=0)


# ------------------------------------------------------------------- open_sequence's policy


def _write_7scenes(seq: Path, frames: list[Frame], W: np.ndarray, ext: str = "jpg") -> None:
    """A 7-Scenes-layout copy of ``frames`` (JPEG colour) with poses in the world W."""
    seq.mkdir(parents=True)
    for i, f in enumerate(frames):
        mm = np.round(f.depth * 1000).astype(np.uint16)
        mm[f.depth == 0] = 65535
        Image.fromarray(mm).save(seq / f"frame-{i:06d}.depth.png")
        Image.fromarray(f.rgb).save(seq / f"frame-{i:06d}.color.{ext}", quality=90)
        T = W @ f.T_wc
        (seq / f"frame-{i:06d}.pose.txt").write_text(
            "\n".join(" ".join(f"{v:.9e}" for v in row) for row in T)
        )


def test_open_sequence_gravity_policy(synth_scans, synth_frames, tmp_path):
    scan, frames = synth_scans[0], synth_frames[0]
    # ScanNet export / SynthRooms: z-up already, auto leaves it alone (and does not warn)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        r = open_sequence(scan, load_labels=False)
    assert isinstance(r, ScanNetExportReader)
    on = open_sequence(scan, gravity="on", gravity_frames=4, load_labels=False)
    assert isinstance(on, GravityAligned) and isinstance(on.source, ScanNetExportReader)
    assert on.estimate is not None and on.estimate.frames == 4
    assert angle_deg(on.estimate.up, Z) < MAX_ERR_DEG
    # .sens: z-up, auto off
    write_sens(tmp_path / "scene.sens", frames[:2])
    assert isinstance(open_sequence(tmp_path / "scene.sens"), SensReader)
    assert isinstance(open_sequence(tmp_path / "scene.sens", gravity="on"), GravityAligned)
    # 7-Scenes (JPEG colour) in its first camera's world: auto aligns it
    W = invert_rigid(frames[0].T_wc)
    seq = tmp_path / "synthroom" / "seq-01"
    _write_7scenes(seq, frames, W)
    r7 = open_sequence(seq, K=frames[0].K)
    assert isinstance(r7, GravityAligned) and isinstance(r7.source, SevenScenesReader)
    assert r7.estimate is not None and r7.estimate.method == METHOD_NORMALS
    err = angle_deg(r7.estimate.up, W[:3, :3] @ Z)
    assert err < MAX_ERR_DEG, f"7-Scenes copy: up off by {err:.2f} deg"
    assert r7.frame_ids == list(range(len(frames)))
    for f, orig in zip(r7, frames, strict=True):
        # aligned pose = original z-up pose up to a turn about z and a shift
        A = f.T_wc @ invert_rigid(orig.T_wc)
        assert angle_deg(A[:3, :3] @ Z, Z) < MAX_ERR_DEG
        assert abs(A[2, 3]) < 0.1  # floor back at z ~ 0
    off = open_sequence(seq, gravity="off", K=frames[0].K)
    assert isinstance(off, SevenScenesReader)
    np.testing.assert_allclose(off.frame(0).T_wc, np.eye(4), atol=1e-6)
    # policy table and bad values
    assert [gravity_enabled(f) for f in ("scannet", "sens", "7scenes", "tum")] == [
        False,
        False,
        True,
        True,
    ]
    assert gravity_enabled("scannet", "on") and not gravity_enabled("tum", "off")
    with pytest.raises(ValueError, match="gravity must be one of auto, on, off"):
        open_sequence(seq, gravity="yes")


def test_run_command_records_the_transform(synth_scans):
    from online3d.cli import build_parser
    from online3d.data.readers import gravity_record

    args = build_parser().parse_args(["run", "--input", "x", "--gravity", "on"])
    assert args.gravity == "on"
    assert build_parser().parse_args(["run", "--input", "x"]).gravity == "auto"
    with pytest.raises(SystemExit):
        build_parser().parse_args(["run", "--input", "x", "--gravity", "maybe"])
    on = open_sequence(REAL, gravity="on", load_labels=False)
    rec = gravity_record(on, "on", "scannet")
    assert rec["applied"] and rec["method"] == METHOD_NORMALS
    np.testing.assert_allclose(rec["T_align"], on.T_align)
    assert "aligned from 5 frame(s)" in rec["description"]
    off = gravity_record(open_sequence(synth_scans[0], load_labels=False), "auto", "scannet")
    assert not off["applied"] and off["T_align"] == np.eye(4).tolist()
