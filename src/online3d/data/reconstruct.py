"""Reconstructed scenes: the union of a scan's frames, as the paper's offline models see them.

The paper trains its offline baselines (M_Rec) on point clouds reconstructed from the RGB-D
frames. A cloud sampled from the scene's ground-truth mesh is not the same thing: its colours
are the unshaded albedo and it has no sensor noise, so a model trained on it does poorly on a
sequence's back-projected points. This module builds the reconstructed version through the one
preprocessing path (:func:`~online3d.data.preprocess.preprocess_frame`), thinned to one point
per voxel.

Reconstructing a scene reads and back-projects every frame (seconds per scene), so
:func:`offline_training_scenes` keeps each result in a disk cache (``$ONLINE3D_CACHE``, default
``~/.cache/online3d``; ``ONLINE3D_CACHE=off`` disables it) keyed by the scene folder, the size
and modification time of every file in it, and the reconstruction settings: an edited scene or
another setting is reconstructed again.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import tempfile
import zipfile
from pathlib import Path

import numpy as np
from tqdm import tqdm

from online3d.data.dataset import load_scene_boxes, load_scene_ground_truth
from online3d.data.preprocess import PreprocessConfig, preprocess_frame
from online3d.data.scene import SceneGroundTruth


def thin_to_voxels(points: np.ndarray, voxel: float) -> np.ndarray:
    """Indices of the first point in every occupied voxel, in input order.

    Args:
        points: (N, 3) float world metres.
        voxel: voxel edge in metres.

    Returns:
        (M,) int64 sorted indices into ``points``.
    """
    if len(points) == 0:
        return np.zeros(0, dtype=np.int64)
    keys = np.floor(points / voxel).astype(np.int64)
    _, first = np.unique(keys, axis=0, return_index=True)
    return np.sort(first).astype(np.int64)


def reconstruct_scene(
    scene_dir: str | Path,
    config: PreprocessConfig,
    voxel: float = 0.02,
    keyframe_interval: int = 1,
    label_map: str | None = None,
) -> SceneGroundTruth:
    """The scene's frames back-projected into one labelled cloud, one point per voxel.

    Args:
        scene_dir: a ScanNet-layout scene folder with ``label-filt`` / ``instance-filt``.
        config: point sampling per frame (use the evaluation setting, so that training
            clouds look like the sequences the offline model is run on).
        voxel: thinning voxel in metres.
        keyframe_interval: use every k-th frame.
        label_map: ScanNet TSV for raw label ids (SynthRooms: not needed).

    Returns:
        A :class:`SceneGroundTruth` whose points / colours / labels come from the frames and
        whose boxes are the scene's GT boxes.

    Raises:
        ValueError: the scene has no frames with labels and valid depth.
    """
    from online3d.data.readers import ScanNetExportReader

    config = dataclasses.replace(config, image_size=None)  # the image is not kept: skip resizing
    scene_dir = Path(scene_dir)
    reader = ScanNetExportReader(
        scene_dir, keyframe_interval=keyframe_interval, label_map=label_map
    )
    pts, cols, sem, ins = [], [], [], []
    for frame in reader:
        if frame.semantic is None:
            continue
        f = preprocess_frame(frame, config)
        if len(f.points) == 0:
            continue
        pts.append(f.points.numpy())
        cols.append(f.colors.numpy())
        assert f.labels is not None  # the frame has a semantic image
        sem.append(f.labels.numpy())
        ins.append(
            f.instances.numpy() if f.instances is not None else np.zeros(len(f.points), np.int64)
        )
    if not pts:
        raise ValueError(f"{scene_dir}: no frame with labels and valid depth to reconstruct from")
    points = np.concatenate(pts)
    keep = thin_to_voxels(points, voxel)
    semantic = np.concatenate(sem)
    boxes = load_scene_boxes(scene_dir, label_map)
    return SceneGroundTruth(
        name=scene_dir.name,
        points=points[keep].astype(np.float32),
        colors=np.clip(np.round(np.concatenate(cols)[keep] * 255.0), 0, 255).astype(np.uint8),
        semantic=semantic[keep].astype(np.int64),
        instance=np.concatenate(ins)[keep].astype(np.int32),
        boxes=boxes.boxes.astype(np.float32),
        box_classes=boxes.classes.astype(np.int64),
        box_instances=boxes.instances.astype(np.int32),
    )


CACHE_VERSION = 1
_FIELDS = ("points", "colors", "semantic", "instance", "boxes", "box_classes", "box_instances")


def cache_dir() -> Path | None:
    """The reconstruction cache folder (``$ONLINE3D_CACHE`` or ``~/.cache/online3d``, plus
    ``reconstructed/``), or None where ``ONLINE3D_CACHE`` is ``off``."""
    env = os.environ.get("ONLINE3D_CACHE", "")
    if env.lower() in ("off", "0", "none"):
        return None
    root = Path(env).expanduser() if env else Path.home() / ".cache" / "online3d"
    return root / "reconstructed"


def reconstruction_key(
    scene_dir: str | Path,
    config: PreprocessConfig,
    voxel: float,
    keyframe_interval: int,
    label_map: str | None,
) -> str:
    """SHA-256 (hex) naming one scene's reconstruction: the resolved scene folder, the relative
    path, size and modification time (ns) of every file under it, and the settings."""
    scene_dir = Path(scene_dir).resolve()
    files = sorted(p for p in scene_dir.rglob("*") if p.is_file())
    stamps = [(str(p.relative_to(scene_dir)), st.st_size, st.st_mtime_ns)
              for p, st in ((p, p.stat()) for p in files)]  # fmt: skip
    spec = {
        "version": CACHE_VERSION,
        "scene": str(scene_dir),
        "files": stamps,
        "config": dataclasses.asdict(dataclasses.replace(config, image_size=None)),
        "voxel": float(voxel),
        "keyframe_interval": int(keyframe_interval),
        "label_map": None if label_map is None else str(Path(label_map).resolve()),
    }
    return hashlib.sha256(json.dumps(spec, sort_keys=True, default=str).encode()).hexdigest()


def _load_cached(path: Path, name: str) -> SceneGroundTruth | None:
    try:
        with np.load(path, allow_pickle=False) as z:
            return SceneGroundTruth(name=name, **{f: z[f] for f in _FIELDS})
    except (OSError, EOFError, KeyError, ValueError, zipfile.BadZipFile):  # damaged: redo
        return None


def _save_cached(path: Path, gt: SceneGroundTruth) -> None:
    """Write atomically (a temporary file renamed into place): a reader or a second process
    never sees half a file."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".npz.tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            np.savez(f, **{k: getattr(gt, k) for k in _FIELDS})
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def cached_reconstruction(
    scene_dir: str | Path,
    config: PreprocessConfig,
    voxel: float = 0.02,
    keyframe_interval: int = 1,
    label_map: str | None = None,
    cache: Path | None = None,
) -> SceneGroundTruth:
    """:func:`reconstruct_scene`, read from ``cache`` (a folder) where an identical
    reconstruction was kept, else computed and kept there; ``cache`` None: always computed."""
    if cache is None:
        return reconstruct_scene(scene_dir, config, voxel, keyframe_interval, label_map)
    key = reconstruction_key(scene_dir, config, voxel, keyframe_interval, label_map)
    path = Path(cache) / f"{Path(scene_dir).name}-{key[:24]}.npz"
    if path.is_file():
        gt = _load_cached(path, Path(scene_dir).name)
        if gt is not None:
            return gt
    gt = reconstruct_scene(scene_dir, config, voxel, keyframe_interval, label_map)
    try:
        _save_cached(path, gt)
    except OSError:  # a read-only or full cache folder costs time, never the result
        pass
    return gt


def offline_training_scenes(
    scene_dirs: list[Path],
    source: str,
    config: PreprocessConfig,
    voxel: float = 0.02,
    keyframe_interval: int = 1,
    label_map: str | None = None,
    progress: bool = True,
    cache: Path | None | str = "default",
    start: int = 0,
) -> list[SceneGroundTruth]:
    """The clouds an offline (stage 0) model trains on, one per scene.

    Args:
        scene_dirs: scene folders.
        source: "reconstructed" (:func:`reconstruct_scene`) or "mesh" (the GT scene cloud).
        config, voxel, keyframe_interval, label_map: as :func:`reconstruct_scene`.
        progress: show a progress bar.
        cache: reconstruction cache folder; "default": :func:`cache_dir`; None: no cache.
        start: begin at this scene and wrap around (the result keeps ``scene_dirs``' order).
            Training ranks start at ``rank * len / world``: each reconstructs its share and
            then reads the others' from the cache, so ``world`` processes share the work.

    Raises:
        ValueError: an unknown ``source``.
    """
    if source not in ("reconstructed", "mesh"):
        raise ValueError(f"data.offline_source {source!r}: use 'reconstructed' or 'mesh'")
    folder = cache_dir() if cache == "default" else None if cache is None else Path(cache)
    n = len(scene_dirs)
    order = [(start + i) % n for i in range(n)] if n else []
    out: list[SceneGroundTruth | None] = [None] * n
    for i in tqdm(order, desc=f"{source} scenes", disable=not progress):
        d = scene_dirs[i]
        if source == "mesh":
            out[i] = load_scene_ground_truth(d, label_map)
        else:
            out[i] = cached_reconstruction(d, config, voxel, keyframe_interval, label_map, folder)
    return [g for g in out if g is not None]
