"""Corrupt reader files for ``bench_fuzz.py``: the ``READER_KINDS`` of ``fuzz_corruptions``.

``ReaderFixtures`` holds a pristine tiny ScanNet export and ``.sens`` file; ``reader_kind``
corrupts a fresh copy of one of them as the named kind says, and ``open_reader`` reads it.
"""

from __future__ import annotations

import shutil
import struct
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from fuzz_corruptions import _pick
from PIL import Image

from online3d.data.frame import Frame
from online3d.data.readers import ScanNetExportReader, SensReader


# ----------------------------------------------------------------------------- reader kinds
@dataclass
class ReaderFixtures:
    """Pristine tiny files the reader kinds corrupt copies of."""

    scannet: Path
    sens: Path
    work: Path
    frames: int


def write_scannet_export(root: Path, frames: list[Frame]) -> None:
    """A minimal ScanNet export scene: color/*.jpg, depth/*.png (mm), pose/*.txt, intrinsic."""
    for sub in ("color", "depth", "pose", "intrinsic"):
        (root / sub).mkdir(parents=True, exist_ok=True)
    K4 = np.eye(4)
    K4[:3, :3] = frames[0].K
    np.savetxt(root / "intrinsic" / "intrinsic_depth.txt", K4, fmt="%.6f")
    np.savetxt(root / "intrinsic" / "intrinsic_color.txt", K4, fmt="%.6f")
    for i, f in enumerate(frames):
        Image.fromarray(f.rgb).save(root / "color" / f"{i}.jpg", quality=90)
        mm = np.clip(np.rint(f.depth * 1000), 0, 65535).astype(np.uint16)
        Image.fromarray(mm).save(root / "depth" / f"{i}.png")
        np.savetxt(root / "pose" / f"{i}.txt", f.T_wc, fmt="%.9f")


def _truncate(path: Path, rng: np.random.Generator) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: int(rng.integers(0, max(1, int(len(data) * 0.9))))])


def _sens_layout(path: Path) -> tuple[int, list[tuple[int, int, int]]]:
    """(offset of the frame count, [(frame start, colour bytes, depth bytes)]) of a .sens."""
    data = path.read_bytes()
    (n_name,) = struct.unpack_from("<Q", data, 4)
    tail = 4 + 8 + n_name + 256
    count_at = tail + struct.calcsize("<ii4If")
    (n,) = struct.unpack_from("<Q", data, count_at)
    pos, frames = count_at + 8, []
    for _ in range(n):
        c, dep = struct.unpack_from("<2Q", data, pos + 64 + 16)
        frames.append((pos, c, dep))
        pos += 96 + c + dep
    return count_at, frames


def reader_kind(name: str, fx: ReaderFixtures, rng: np.random.Generator) -> tuple[Path, Path, str]:
    """Corrupt a fresh copy; returns (what to open, the file that must be named, expected)."""
    work = Path(tempfile.mkdtemp(dir=fx.work))
    i = int(rng.integers(fx.frames))
    if name.startswith("sens"):
        path = work / "scene0000_00.sens"
        shutil.copy(fx.sens, path)
        data = bytearray(path.read_bytes())
        count_at, frames = _sens_layout(path)
        if name == "sens_truncated":
            end = frames[-1][0] + 96 + frames[-1][1] + frames[-1][2]
            path.write_bytes(bytes(data[: int(rng.integers(0, end))]))
        elif name == "sens_depth_corrupt":
            start, c, dep = frames[i]
            at = start + 96 + c + int(rng.integers(dep))
            data[at] ^= int(rng.integers(1, 256))
            path.write_bytes(bytes(data))
        elif name == "sens_header_corrupt":
            which = int(rng.integers(5))
            if which == 0:
                struct.pack_into("<I", data, 0, int(rng.integers(5, 2**32)))  # version
            elif which == 1:
                struct.pack_into("<Q", data, count_at, int(rng.integers(10**4, 2**40)))
            elif which == 2:
                struct.pack_into("<i", data, count_at - 28, 7)  # colour compression
            elif which == 3:
                struct.pack_into("<I", data, count_at - 12, 0)  # depth width
            else:
                struct.pack_into("<f", data, count_at - 4, 0.0)  # depth shift
            path.write_bytes(bytes(data))
        return path, path, "reader"
    root = work / "scene0000_00"
    shutil.copytree(fx.scannet, root)
    if name == "scannet_depth_truncated":
        bad = root / "depth" / f"{i}.png"
        _truncate(bad, rng)
    elif name == "scannet_color_truncated":
        bad = root / "color" / f"{i}.jpg"
        _truncate(bad, rng)
    elif name == "scannet_image_garbage":
        bad = root / str(rng.choice(["depth", "color"])) / f"{i}.png"
        if bad.parent.name == "color":
            bad = bad.with_suffix(".jpg")
        which = int(rng.integers(3))
        if which == 0:
            bad.write_bytes(rng.integers(0, 256, int(rng.integers(0, 4096)), np.uint8).tobytes())
        elif which == 1:
            data = bytearray(bad.read_bytes())
            data[:16] = rng.integers(0, 256, 16, np.uint8).tobytes()
            bad.write_bytes(bytes(data))
        elif bad.parent.name == "depth":  # an 8-bit colour PNG where 16-bit depth belongs
            Image.fromarray(np.zeros((8, 8, 3), np.uint8)).save(bad, format="PNG")
        else:
            bad.write_bytes(b"")
    elif name == "scannet_pose_corrupt":
        bad = root / "pose" / f"{i}.txt"
        bad.write_bytes(
            _pick(
                rng,
                [
                    lambda: b"",
                    lambda: b"1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0\n",
                    lambda: b"pose lost\n",
                    lambda: bytes(rng.integers(128, 256, 64, np.uint8)),
                    lambda: b"1 0 0 0 0 1 0 0 0 0 1 0 0 0 0 1 5\n",
                ],
            )
        )
    elif name == "scannet_intrinsic_corrupt":
        bad = root / "intrinsic" / "intrinsic_depth.txt"
        which = int(rng.integers(3))
        if which == 0:
            bad.unlink()
        else:
            bad.write_bytes(b"" if which == 1 else b"fx fy cx cy\n")
    elif name == "scannet_file_missing":
        bad = root / str(rng.choice(["color", "pose"])) / f"{i}.txt"
        if bad.parent.name == "color":
            bad = bad.with_suffix(".jpg")
        bad.unlink()
    elif name == "scannet_pose_non_rigid":
        bad = root / "pose" / f"{i}.txt"
        T = np.loadtxt(bad)
        T[:3, :3] *= rng.uniform(1.2, 3.0)
        np.savetxt(bad, T)
        return root, bad, "reader-frame"
    else:
        raise ValueError(f"unknown reader kind {name}")
    return root, bad, "reader"


def open_reader(path: Path) -> list[Frame]:
    reader = SensReader(path) if path.suffix == ".sens" else ScanNetExportReader(path)
    return list(reader)
