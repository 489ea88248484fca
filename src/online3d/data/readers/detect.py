"""Open an RGB-D sequence of any supported format: :func:`open_sequence`."""

from __future__ import annotations

import inspect
from pathlib import Path

from online3d.data.readers.common import Reader, ReaderError
from online3d.data.readers.scannet import ScanNetExportReader
from online3d.data.readers.sens import SensReader
from online3d.data.readers.sevenscenes import SevenScenesReader
from online3d.data.readers.tum import TumReader

KNOWN_FORMATS = (
    "ScanNet export folder (color/, depth/, pose/, intrinsic/intrinsic_depth.txt)",
    "ScanNet .sens file (or a folder holding exactly one <scene>.sens)",
    "7-Scenes sequence folder (frame-XXXXXX.color.png / .depth.png / .pose.txt)",
    "TUM RGB-D folder (rgb.txt, depth.txt, groundtruth.txt)",
)


def detect_format(path: str | Path) -> str:
    """One of "scannet", "sens", "7scenes", "tum"; raises :class:`ReaderError` otherwise."""
    p = Path(path)
    if p.is_file() and p.suffix.lower() == ".sens":
        return "sens"
    if p.is_dir():
        if all((p / sub).is_dir() for sub in ("depth", "pose")) and (p / "color").is_dir():
            return "scannet"
        if (p / "depth.txt").is_file() and (p / "rgb.txt").is_file():
            return "tum"
        if next(p.glob("frame-*.depth.png"), None) is not None:
            return "7scenes"
        if len(list(p.glob("*.sens"))) == 1:
            return "sens"
    what = "does not exist" if not p.exists() else "is not in a format I know"
    raise ReaderError(f"{p} {what}; known formats: " + "; ".join(KNOWN_FORMATS))


def open_sequence(path: str | Path, **kw: object) -> Reader:
    """A lazy reader for the sequence at ``path``; ``kw`` go to the reader's constructor
    (e.g. ``keyframe_interval=20``, ``label_map=...``, ``K=...``)."""
    p = Path(path)
    fmt = detect_format(p)
    if fmt == "sens" and p.is_dir():
        p = next(p.glob("*.sens"))
    cls = {
        "scannet": ScanNetExportReader,
        "sens": SensReader,
        "7scenes": SevenScenesReader,
        "tum": TumReader,
    }[fmt]
    sig = inspect.signature(cls)
    try:
        sig.bind(p, **kw)
    except TypeError as e:
        accepted = ", ".join(list(sig.parameters)[1:])
        raise TypeError(
            f"open_sequence({p}): {cls.__name__} takes {accepted}; got {sorted(kw)} ({e})"
        ) from e
    return cls(p, **kw)  # type: ignore[arg-type]
