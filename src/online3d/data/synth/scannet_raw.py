"""SynthRooms in ScanNet's *download* layout: what ``online3d prepare scannet`` reads.

Layout of ``out_dir``::

    scans/<scene>/<scene>.sens                        frames (colour 2x the depth size,
                                                      zlib depth in mm, raw poses)
    scans/<scene>/<scene>_vh_clean_2.ply              vertices x y z red green blue alpha
    scans/<scene>/<scene>_vh_clean_2.labels.ply       the same vertices + ``label`` (NYU40 id)
    scans/<scene>/<scene>_vh_clean_2.0.010000.segs.json   ``segIndices`` per vertex
    scans/<scene>/<scene>.aggregation.json            ``segGroups`` [{objectId, label, ...}]
    scans/<scene>/<scene>.txt                         ``axisAlignment = <16 floats>`` and sizes
    scans/<scene>/<scene>_2d-label-filt.zip           ``label-filt/<i>.png`` (16-bit raw ids)
    scans/<scene>/<scene>_2d-instance-filt.zip        ``instance-filt/<i>.png`` (8-bit ids)
    scannetv2-labels.combined.tsv, scannetv2_train.txt, scannetv2_val.txt

Unlike the export layout (:mod:`online3d.data.synth.writer`), the scene is stored in an
*unaligned* world frame, as real ScanNet is: with ``A`` the scene's ``axisAlignment`` (a
rotation about z by a non-multiple of 90 degrees plus a translation, see
:func:`axis_alignment`), poses are ``A^-1 @ T_wc`` and vertices ``A^-1 @ p``, so ``A`` maps
the download back to the generator's aligned frame. Depth and labels are per camera and are
unchanged. The "mesh" is the generator's labelled scene point cloud (no faces).

Colour is stored at twice the depth resolution (upsampled from the render; the colour
intrinsics in the header are scaled to match), 2D label and instance images at the colour
resolution (nearest). Segments are cells of 0.5 m of one instance and one label (ids are
not contiguous, as ScanNet's are not); each object is one ``segGroups`` entry with
``objectId = instance - 1`` and its SCANNET20 class name as ``label`` (the label TSV maps it).
Walls, floor and ceiling (instance 0) are in no group.
"""

from __future__ import annotations

import contextlib
import io
import json
import zipfile
from collections.abc import Collection, Iterator
from pathlib import Path

import numpy as np
from PIL import Image
from tqdm import tqdm

from online3d.data.frame import Frame
from online3d.data.readers.common import resize_nearest
from online3d.data.readers.scannet_scene import apply_transform
from online3d.data.readers.sens import write_sens
from online3d.data.synth import writer as wr
from online3d.data.synth.generate import SynthConfig, SynthScene
from online3d.fileio import atomic_path, atomic_write_text
from online3d.optional import require

COLOR_SCALE = 2
"""Stored colour size / depth size (ScanNet: 1296x968 colour, 640x480 depth)."""

SEGMENT_CELL = 0.5
"""Edge (metres) of the cells that split an instance / label into segments."""

_ZIP_DATE = (1980, 1, 1, 0, 0, 0)  # fixed member dates: the same scene gives the same zip


def axis_alignment(seed: int, index: int) -> np.ndarray:
    """The ``axisAlignment`` A of raw scene ``index`` of ``seed``: (4, 4) float64 mapping the
    written (raw) world to the generator's aligned world: a rotation about z by 10..80 degrees
    plus 0, 90, 180 or 270, and a translation of up to 3 m in x, y and 0.5 m in z. The values
    are rounded as :func:`format_matrix` writes them, so the file holds A exactly."""
    rng = np.random.default_rng([seed, index, 7])
    a = np.deg2rad(rng.uniform(10.0, 80.0) + 90.0 * int(rng.integers(0, 4)))
    A = np.eye(4)
    A[:2, :2] = [[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]
    A[:3, 3] = [rng.uniform(-3, 3), rng.uniform(-3, 3), rng.uniform(-0.5, 0.5)]
    return np.array(format_matrix(A).split(), dtype=np.float64).reshape(4, 4)


def format_matrix(M: np.ndarray) -> str:
    """A 4x4 matrix as 16 space-separated row-major numbers (12 significant digits)."""
    return " ".join(f"{float(v):.12g}" for v in np.asarray(M).ravel())


def segments(points: np.ndarray, nyu40: np.ndarray, instance: np.ndarray) -> np.ndarray:
    """Over-segmentation of the scene points: (P,) int64 segment id per point.

    Args:
        points: (P, 3) world metres (any frame); nyu40: (P,) label ids; instance: (P,) ids.

    Points share a segment when they have one instance id, one label and one
    ``SEGMENT_CELL`` cell; ids are ``3 * k + 1`` (k = 0, 1, ...), deliberately not contiguous.
    """
    cell = np.floor(np.asarray(points, dtype=np.float64) / SEGMENT_CELL).astype(np.int64)
    key = np.column_stack([np.asarray(instance), np.asarray(nyu40), cell])
    _, inverse = np.unique(key, axis=0, return_inverse=True)
    return inverse.reshape(-1).astype(np.int64) * 3 + 1


def _write_vertex_ply(path: Path, fields: list[tuple[str, np.ndarray, str]]) -> None:
    n = len(fields[0][1])
    arr = np.empty(n, dtype=[(name, dt) for name, _, dt in fields])
    for name, values, _ in fields:
        arr[name] = values
    ply = require("plyfile", "writing ScanNet-format meshes")
    with atomic_path(path) as tmp:
        ply.PlyData([ply.PlyElement.describe(arr, "vertex")], text=False).write(str(tmp))


def _png(img: np.ndarray) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(img).save(buf, format="PNG", compress_level=1)
    return buf.getvalue()


def _scene_txt(scene: SynthScene, A: np.ndarray, K_color: np.ndarray, n: int) -> str:
    w, h = scene.config.width, scene.config.height
    lines = [
        f"axisAlignment = {format_matrix(A)}",
        f"colorHeight = {h * COLOR_SCALE}",
        f"colorWidth = {w * COLOR_SCALE}",
        f"depthHeight = {h}",
        f"depthWidth = {w}",
        f"fx_color = {K_color[0, 0]:.6f}",
        f"fx_depth = {scene.K[0, 0]:.6f}",
        f"fy_color = {K_color[1, 1]:.6f}",
        f"fy_depth = {scene.K[1, 1]:.6f}",
        f"mx_color = {K_color[0, 2]:.6f}",
        f"mx_depth = {scene.K[0, 2]:.6f}",
        f"my_color = {K_color[1, 2]:.6f}",
        f"my_depth = {scene.K[1, 2]:.6f}",
        f"numColorFrames = {n}",
        f"numDepthFrames = {n}",
        "numIMUmeasurements = 0",
        f"sceneType = {scene.room_type}",
    ]
    return "\n".join(lines) + "\n"


def write_raw_scene(
    scene: SynthScene,
    scans_dir: str | Path,
    lost_frames: Collection[int] = (),
    label_zips: bool = True,
    progress: bool = False,
) -> Path:
    """Write one scene as ScanNet's download holds it (module docstring); returns its folder.

    Args:
        scene: the generated scene.
        scans_dir: the ``scans`` folder; the scene goes to ``scans_dir / scene.name``.
        lost_frames: frame numbers whose pose is written as ``-inf`` (ScanNet's mark for
            lost tracking); their images are written as usual.
        label_zips: also write ``<scene>_2d-label-filt.zip`` / ``_2d-instance-filt.zip``.
        progress: show a progress bar over the frames.
    """
    d = Path(scans_dir) / scene.name
    d.mkdir(parents=True, exist_ok=True)
    name, cfg = scene.name, scene.config
    A = axis_alignment(scene.seed, scene.index)
    A_inv = np.linalg.inv(A)
    s = COLOR_SCALE
    cw, ch = cfg.width * s, cfg.height * s
    K_color = scene.K.copy()
    K_color[:2, :2] *= s
    K_color[:2, 2] = (scene.K[:2, 2] + 0.5) * s - 0.5

    zips: list[zipfile.ZipFile] = []

    def frames() -> Iterator[Frame]:
        for f in tqdm(range(cfg.frames), desc=name, disable=not progress, leave=False):
            v = scene.render(f)
            if zips:
                lab = resize_nearest(v.nyu40.astype(np.uint16), ch, cw)
                ins = resize_nearest(v.instance, ch, cw)
                ins = ins.astype(np.uint8 if ins.max() <= 255 else np.uint16)
                zips[0].writestr(zipfile.ZipInfo(f"label-filt/{f}.png", _ZIP_DATE), _png(lab))
                zips[1].writestr(zipfile.ZipInfo(f"instance-filt/{f}.png", _ZIP_DATE), _png(ins))
            yield Frame(
                rgb=v.rgb,
                depth=v.depth,
                K=scene.K,
                T_wc=A_inv @ v.T_wc,
                index=f,
                timestamp=f / 30.0,
                source=name,
            )

    with contextlib.ExitStack() as stack:  # zips close, then land atomically (or vanish)
        if label_zips:
            for suffix in ("_2d-label-filt.zip", "_2d-instance-filt.zip"):
                tmp = stack.enter_context(atomic_path(d / f"{name}{suffix}"))
                zips.append(stack.enter_context(zipfile.ZipFile(tmp, "w", zipfile.ZIP_STORED)))
        write_sens(
            d / f"{name}.sens",
            frames(),
            color_intrinsic=K_color,
            color_size=(cw, ch),
            lost=lost_frames,
            sensor_name="StructureSensor (synthrooms)",
        )

    c = scene.cloud
    pts = apply_transform(A_inv, c["points"]).astype(np.float32)
    rgb = c["colors"]
    alpha = np.full(len(pts), 255, dtype=np.uint8)
    xyzrgba = [("x", pts[:, 0], "f4"), ("y", pts[:, 1], "f4"), ("z", pts[:, 2], "f4")]
    xyzrgba += [(k, rgb[:, i], "u1") for i, k in enumerate(("red", "green", "blue"))]
    xyzrgba.append(("alpha", alpha, "u1"))
    _write_vertex_ply(d / f"{name}_vh_clean_2.ply", xyzrgba)
    _write_vertex_ply(d / f"{name}_vh_clean_2.labels.ply", [*xyzrgba, ("label", c["nyu40"], "u2")])
    seg = segments(c["points"], c["nyu40"], c["instance"])
    segs_name = f"{name}_vh_clean_2.0.010000.segs.json"
    segs_doc = {"params": {"segMinVerts": 1, "cell": SEGMENT_CELL}, "sceneId": name}
    segs_doc["segIndices"] = seg.tolist()
    atomic_write_text(d / segs_name, json.dumps(segs_doc))
    groups = []
    for o in scene.objects:
        ids = np.unique(seg[c["instance"] == o.instance]).tolist()
        groups.append(
            {
                "id": o.instance - 1,
                "objectId": o.instance - 1,
                "segments": ids,
                "label": o.cls,
            }
        )
    agg = {"sceneId": f"scannet.{name}", "appId": "synthrooms", "segGroups": groups}
    agg["segmentsFile"] = f"scannet.{segs_name}"
    atomic_write_text(d / f"{name}.aggregation.json", json.dumps(agg, indent=1))
    atomic_write_text(d / f"{name}.txt", _scene_txt(scene, A, K_color, cfg.frames))
    return d


def generate_raw_dataset(
    out_dir: str | Path,
    scenes: int,
    seed: int,
    config: SynthConfig | None = None,
    label_zips: bool = True,
    progress: bool = True,
) -> list[Path]:
    """Write scenes ``0..scenes-1`` of ``seed`` in ScanNet's download layout.

    The last ``ceil(scenes / 5)`` scenes (none when ``scenes == 1``) are listed in
    ``scannetv2_val.txt``, the others in ``scannetv2_train.txt``.

    Returns:
        The scene folders ``out_dir/scans/<scene>``, in index order.
    """
    if scenes < 1 or seed < 0:
        raise ValueError(
            f"generate_raw_dataset: need scenes >= 1 and seed >= 0, got {scenes}, {seed}"
        )
    config = config or SynthConfig()
    out = Path(out_dir)
    (out / "scans").mkdir(parents=True, exist_ok=True)
    wr.write_label_tsv(out / wr.LABEL_TSV)
    paths = []
    for i in tqdm(range(scenes), desc="scenes", disable=not progress or scenes == 1):
        scene = SynthScene.sample(seed, i, config)
        paths.append(
            write_raw_scene(scene, out / "scans", label_zips=label_zips, progress=progress)
        )
    n_val = 0 if scenes == 1 else -(-scenes // 5)
    names = [p.name for p in paths]
    train, val = names[: scenes - n_val], names[scenes - n_val :]
    atomic_write_text(out / "scannetv2_train.txt", "".join(f"{n}\n" for n in train))
    atomic_write_text(out / "scannetv2_val.txt", "".join(f"{n}\n" for n in val))
    return paths
