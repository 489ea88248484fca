"""ScanNet .sens: write_sens / SensReader round trip and a file packed by hand from the spec."""

from __future__ import annotations

import struct
import zlib
from pathlib import Path

import numpy as np
import pytest

from online3d.data.frame import Frame
from online3d.data.readers import ReaderError, SensReader, open_sequence, write_sens

H, W = 12, 16
K = np.array([[20.0, 0, 7.5], [0, 21.0, 5.5], [0, 0, 1]])


def _rotation(rng: np.random.Generator) -> np.ndarray:
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    return q * np.sign(np.linalg.det(q))


def make_frames(n: int, seed: int = 0) -> list[Frame]:
    rng = np.random.default_rng(seed)
    v, u = np.mgrid[0:H, 0:W]
    frames = []
    for i in range(n):
        T = np.eye(4)
        T[:3, :3] = _rotation(rng)
        T[:3, 3] = rng.normal(size=3)
        T = T.astype(np.float32).astype(np.float64)  # .sens stores float32 poses
        mm = rng.integers(0, 8000, size=(H, W)).astype(np.uint16)
        rgb = np.stack([u * 15, v * 20, np.full_like(u, 40 * i)], axis=-1).astype(np.uint8)
        frames.append(Frame(rgb=rgb, depth=mm.astype(np.float32) / 1000, K=K, T_wc=T, index=i))
    return frames


def test_round_trip(tmp_path):
    frames = make_frames(5)
    Kc = np.array([[40.0, 0, 15.5], [0, 42.0, 11.5], [0, 0, 1]])
    path = tmp_path / "scene0007_00.sens"
    assert write_sens(path, frames, color_intrinsic=Kc) == 5
    r = SensReader(path)
    assert len(r) == 5 and r.name == "scene0007_00" and r.num_frames_in_file == 5
    np.testing.assert_array_equal(r.K, K)
    np.testing.assert_array_equal(r.K_color, Kc)
    assert r.depth_size == (W, H) and r.depth_shift == 1000.0
    for src, got in zip(frames, r, strict=True):
        assert got.index == src.index and got.source == "scene0007_00"
        np.testing.assert_array_equal(got.depth, src.depth)
        np.testing.assert_array_equal(got.T_wc, src.T_wc)
        np.testing.assert_array_equal(got.K, K)
        err = np.abs(got.rgb.astype(int) - src.rgb.astype(int))
        assert err.mean() < 3 and err.max() < 40  # jpeg
    np.testing.assert_array_equal(r.frame(3).depth, frames[3].depth)


def test_depth_is_quantised_to_millimetres(tmp_path):
    f = make_frames(1)[0]
    depth = np.full((H, W), 1.23449, np.float32)
    depth[0, 0], depth[0, 1] = 70.0, 0.0  # beyond uint16 mm -> invalid
    write_sens(tmp_path / "q.sens", [f.with_(depth=depth)], color_compression="png")
    got = SensReader(tmp_path / "q.sens").frame(0)
    assert got.depth[0, 0] == 0 and got.depth[0, 1] == 0
    np.testing.assert_array_equal(got.depth[1:], np.float32(1234) / np.float32(1000))
    np.testing.assert_array_equal(got.rgb, f.rgb)  # png is lossless


def _hand_packed(path: Path, poses: list[np.ndarray], depths: list[np.ndarray], rgbs) -> None:
    """A .sens written field by field from the format description (raw colour, zlib depth,
    2 IMU records after the frames)."""
    kc = np.array([[30.0, 0, 10, 0], [0, 31, 8, 0], [0, 0, 1, 0], [0, 0, 0, 1]], np.float32)
    kd = np.eye(4, dtype=np.float32)
    kd[:3, :3] = K
    ch, cw = rgbs[0].shape[:2]
    name = b"StructureSensor"
    with path.open("wb") as f:
        f.write(struct.pack("<I", 4) + struct.pack("<Q", len(name)) + name)
        for m in (kc, np.eye(4), kd, np.eye(4)):
            f.write(np.asarray(m, "<f4").tobytes())
        f.write(struct.pack("<ii", 0, 1))
        f.write(struct.pack("<IIII", cw, ch, W, H))
        f.write(struct.pack("<f", 1000.0) + struct.pack("<Q", len(poses)))
        for T, d, c in zip(poses, depths, rgbs, strict=True):
            cdat, ddat = c.tobytes(), zlib.compress(d.astype("<u2").tobytes())
            f.write(np.asarray(T, "<f4").tobytes())
            f.write(struct.pack("<QQQQ", 111, 222, len(cdat), len(ddat)) + cdat + ddat)
        f.write(struct.pack("<Q", 2) + b"\x00" * 2 * 80)  # IMU: ignored


def test_reads_a_hand_packed_file(tmp_path):
    rng = np.random.default_rng(1)
    poses = [np.eye(4), np.eye(4), np.eye(4)]
    poses[1][:3, 3] = (1.0, 2.0, 3.0)
    poses[2][:] = -np.inf  # tracking lost
    depths = [rng.integers(0, 5000, (H, W)).astype(np.uint16) for _ in range(3)]
    rgbs = [np.full((2 * H, 2 * W, 3), (10 * i, 50, 200), np.uint8) for i in range(3)]
    path = tmp_path / "hand.sens"
    _hand_packed(path, poses, depths, rgbs)
    with pytest.warns(UserWarning, match=r"skipping 1 frame.*ids 2"):
        r = SensReader(path)
    assert r.sensor_name == "StructureSensor" and r.color_size == (2 * W, 2 * H)
    assert len(r) == 2 and r.frame_ids == [0, 1]
    f = r.frame(1)
    np.testing.assert_array_equal(f.depth, depths[1].astype(np.float32) / 1000)
    np.testing.assert_array_equal(f.T_wc, poses[1])
    assert f.rgb.shape == (H, W, 3)  # colour resized to depth size
    np.testing.assert_array_equal(f.rgb, rgbs[1][:H, :W])  # uniform image
    np.testing.assert_array_equal(r.K_color[0], [30, 0, 10])
    with pytest.warns(UserWarning, match="ids 2"):
        assert isinstance(open_sequence(path), SensReader)
    with pytest.warns(UserWarning, match="ids 2"):
        assert isinstance(open_sequence(tmp_path), SensReader)  # folder with one .sens


def test_keyframe_interval_and_max_frames(tmp_path):
    frames = make_frames(7)
    write_sens(tmp_path / "k.sens", frames, color_compression="raw", depth_compression="raw_ushort")
    r = SensReader(tmp_path / "k.sens", keyframe_interval=3)
    assert r.frame_ids == [0, 3, 6]
    for i, f in zip([0, 3, 6], r, strict=True):
        np.testing.assert_array_equal(f.rgb, frames[i].rgb)  # raw colour is exact
        np.testing.assert_array_equal(f.depth, frames[i].depth)
        np.testing.assert_array_equal(f.T_wc, frames[i].T_wc)
    assert SensReader(tmp_path / "k.sens", keyframe_interval=2, max_frames=2).frame_ids == [0, 2]


@pytest.mark.parametrize("cut", [10, 460, -1])
def test_truncated_file_names_file_and_frame(tmp_path, cut):
    path = tmp_path / "t.sens"
    write_sens(path, make_frames(3))
    data = path.read_bytes()
    # cut in the header, in frame 0, and in the last frame (the IMU count is 8 bytes)
    end = {10: 10, 460: 460, -1: len(data) - 8 - 5}[cut]
    path.write_bytes(data[:end])
    pattern = {
        10: "truncated .sens file: sensor name",
        460: "truncated .sens file: frame 0 of 3",
        -1: "truncated .sens file: frame 2 of 3",
    }[cut]
    with pytest.raises(ReaderError, match=pattern) as e:
        SensReader(path)
    assert str(path) in str(e.value)


def test_corrupt_depth_and_bad_version(tmp_path):
    path = tmp_path / "c.sens"
    write_sens(path, make_frames(2))
    r = SensReader(path)
    data = bytearray(path.read_bytes())
    fid, at, c_bytes, d_bytes = r._offsets[1]
    data[at + c_bytes : at + c_bytes + d_bytes] = b"\x00" * d_bytes
    path.write_bytes(bytes(data))
    SensReader(path).frame(0)
    with pytest.raises(ReaderError, match=r"c\.sens frame 1: corrupt zlib depth"):
        SensReader(path).frame(1)
    data[0:4] = struct.pack("<I", 3)
    path.write_bytes(bytes(data))
    with pytest.raises(ReaderError, match="version 3"):
        SensReader(path)
    with pytest.raises(ReaderError, match="file not found"):
        SensReader(tmp_path / "missing.sens")


def _replace_depth(path: Path, frame: int, blob: bytes) -> None:
    """Put ``blob`` in place of frame ``frame``'s depth data (and fix its size field)."""
    _, at, c_bytes, d_bytes = SensReader(path)._offsets[frame]
    data = path.read_bytes()
    head = bytearray(data[:at])
    head[at - 8 : at] = struct.pack("<Q", len(blob))  # depth_bytes, last field of the header
    path.write_bytes(bytes(head) + data[at : at + c_bytes] + blob + data[at + c_bytes + d_bytes :])


def test_zlib_bomb_depth_is_stopped_at_the_declared_size(tmp_path, monkeypatch):
    path = tmp_path / "bomb.sens"
    write_sens(path, make_frames(2))
    expected = W * H * 2
    # 64 MiB of zeros compress to ~64 KiB; the header declares a 16x12 depth image
    _replace_depth(path, 1, zlib.compress(b"\x00" * (64 << 20), 9))
    sizes = []
    real = zlib.decompressobj

    class Spy:
        def __init__(self) -> None:
            self.d = real()
            self.eof = False

        def decompress(self, data: bytes, max_length: int = 0) -> bytes:
            out = self.d.decompress(data, max_length)
            sizes.append(len(out))
            self.eof = self.d.eof
            return out

    monkeypatch.setattr(zlib, "decompressobj", Spy)
    r = SensReader(path)
    r.frame(0)
    with pytest.raises(ReaderError) as e:
        r.frame(1)
    msg = str(e.value)
    assert str(path) in msg and "frame 1" in msg
    assert "inflates to more than" in msg and f"16x12x2 = {expected}" in msg
    assert max(sizes) <= expected + 1  # never inflated past the bound


def test_short_and_truncated_zlib_depth_name_the_sizes(tmp_path):
    path = tmp_path / "short.sens"
    write_sens(path, make_frames(2))
    expected = W * H * 2
    _replace_depth(path, 0, zlib.compress(b"\x01" * (expected - 10)))
    with pytest.raises(ReaderError, match=rf"short\.sens frame 0: depth has {expected - 10} bytes"):
        SensReader(path).frame(0)
    _replace_depth(path, 0, zlib.compress(b"\x01" * expected)[:-6])  # stream cut short
    with pytest.raises(ReaderError, match=r"short\.sens frame 0: zlib depth data .* truncated"):
        SensReader(path).frame(0)


def test_size_fields_beyond_the_file_are_refused_before_reading(tmp_path):
    path = tmp_path / "sizes.sens"
    write_sens(path, make_frames(2))
    _, at, _, _ = SensReader(path)._offsets[0]
    data = bytearray(path.read_bytes())
    data[at - 16 : at - 8] = struct.pack("<Q", 1 << 62)  # colour_bytes of frame 0
    path.write_bytes(bytes(data))
    with pytest.raises(ReaderError, match=r"frame 0 of 2 declares 4611686018427387904 colour"):
        SensReader(path)
    # a file that shrinks after the offset table was built is caught before the read too
    path2 = tmp_path / "shrinks.sens"
    write_sens(path2, make_frames(2))
    r = SensReader(path2)
    path2.write_bytes(path2.read_bytes()[: r._offsets[1][1] + 4])
    with pytest.raises(ReaderError, match=r"shrinks\.sens: truncated \.sens file: frame 1 of 2"):
        r.frame(1)
