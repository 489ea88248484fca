"""Scene-level ScanNet ground truth: labelled mesh vertices, instances and object boxes.

Files of ``scene_dir`` (named after the folder, e.g. ``scene0000_00``)::

    <scene>_vh_clean_2.ply                 vertices x, y, z, red, green, blue
    <scene>_vh_clean_2.labels.ply          vertex property ``label`` = NYU40 id
    <scene>_vh_clean_2.0.010000.segs.json  ``segIndices``: segment id per vertex
    <scene>.aggregation.json               ``segGroups``: [{objectId, label, segments}]
    <scene>.txt                            optional; ``axisAlignment = <16 floats>``

Instance id = objectId + 1 on the vertices of the group's segments (0 = none; if two groups
share a segment the later one wins). Every group keeps its instance id, whatever its class;
boxes (axis-aligned min / max of the instance's vertices) are made only for groups whose
aggregation label maps, through the label-map TSV's ``raw_category`` -> ``nyu40id``, to one
of the 18 SCANNET18 object classes. Semantic labels come from the labels PLY.

The axis alignment (a 4x4 matrix that maps the raw scan into a frame whose walls are
axis-aligned) is exposed as ``ScanNetScene.axis_alignment`` and by default **not applied**:
points and boxes are in the mesh's (= the poses') world frame, so they agree with frames read
from the same scene. ``load_scannet_scene(..., align=True)`` applies it to the points and
computes the boxes in the aligned frame (apply it to the poses too: ``A @ T_wc``; ``online3d
prepare scannet`` does both).
"""

from __future__ import annotations

import csv
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from online3d.data.classes import SEMANTIC_TO_OBJECT, apply_lut, nyu40_to_scannet20_lut
from online3d.data.readers.common import ReaderError, find_label_map
from online3d.data.scene import SceneGroundTruth
from online3d.optional import require


@dataclass(frozen=True, eq=False)
class ScanNetScene(SceneGroundTruth):
    """:class:`SceneGroundTruth` plus ScanNet's ``axis_alignment`` ((4, 4) float64 or None;
    applied to ``points`` / ``boxes`` only when ``aligned``) and the vertices' raw NYU40 ids
    ``nyu40`` ((P,) int64, 0 = unannotated; None when not read)."""

    axis_alignment: np.ndarray | None = None
    aligned: bool = False
    nyu40: np.ndarray | None = None


def read_category_map(tsv_path: Path) -> dict[str, int]:
    """ScanNet label-map TSV -> {raw_category name: NYU40 id} (0 where the row has none)."""
    try:
        with tsv_path.open(newline="", encoding="utf-8") as f:
            reader = csv.DictReader(f, delimiter="\t")
            header = reader.fieldnames or []
            if "raw_category" not in header or "nyu40id" not in header:
                raise ReaderError(
                    f"{tsv_path}: expected columns 'raw_category' and 'nyu40id' "
                    f"in the header, got {header[:8]}"
                )
            out: dict[str, int] = {}
            for n, row in enumerate(reader, start=2):
                value = (row.get("nyu40id") or "").strip()
                try:
                    out[(row.get("raw_category") or "").strip()] = int(value) if value else 0
                except ValueError as e:
                    raise ReaderError(
                        f"{tsv_path}: line {n}: nyu40id {value!r} is not an integer"
                    ) from e
    except FileNotFoundError as e:
        raise ReaderError(f"{tsv_path}: label map not found") from e
    except UnicodeDecodeError as e:
        raise ReaderError(f"{tsv_path}: not a text TSV file ({e})") from e
    return out


def read_axis_alignment(txt_path: Path) -> np.ndarray | None:
    """``axisAlignment = ...`` of a ScanNet ``<scene>.txt`` -> (4, 4) float64 (row-major),
    or None if the file or the line is absent."""
    if not txt_path.is_file():
        return None
    for line in txt_path.read_text(encoding="utf-8", errors="replace").splitlines():
        key, sep, value = line.partition("=")
        if sep and key.strip() == "axisAlignment":
            try:
                vals = [float(v) for v in value.split()]
            except ValueError as e:
                raise ReaderError(f"{txt_path}: axisAlignment is not numeric ({e})") from e
            if len(vals) != 16:
                raise ReaderError(f"{txt_path}: axisAlignment has {len(vals)} values, expected 16")
            return np.array(vals, dtype=np.float64).reshape(4, 4)
    return None


def _read_ply(path: Path, props: tuple[str, ...]) -> dict[str, np.ndarray]:
    ply = require("plyfile", "reading ScanNet meshes")
    try:
        vertex = ply.PlyData.read(str(path))["vertex"]
        return {p: np.asarray(vertex[p]) for p in props}
    except FileNotFoundError as e:
        raise ReaderError(f"{path}: file not found") from e
    except KeyError as e:
        raise ReaderError(f"{path}: no vertex element / property {e}") from e
    except Exception as e:  # plyfile raises PlyParseError, ValueError, struct errors ...
        raise ReaderError(f"{path}: cannot parse PLY (corrupt or truncated?): {e}") from e


def _read_json(path: Path, key: str) -> list:
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError as e:
        raise ReaderError(f"{path}: file not found") from e
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ReaderError(f"{path}: cannot parse JSON (corrupt or truncated?): {e}") from e
    if not isinstance(data, dict) or not isinstance(data.get(key), list):
        raise ReaderError(f"{path}: expected a JSON object with a list '{key}'")
    return data[key]


def apply_transform(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """``T @ [p, 1]`` for (N, 3) points (computed in float64); T (4, 4) -> (N, 3) float64."""
    p = np.asarray(points, dtype=np.float64)
    return p @ np.asarray(T, dtype=np.float64)[:3, :3].T + np.asarray(T, dtype=np.float64)[:3, 3]


def load_scannet_scene(
    scene_dir: str | Path, label_map: str | Path | None = None, align: bool = False
) -> ScanNetScene:
    """Read a ScanNet scene's ground truth (see the module docstring for the files).

    Args:
        scene_dir: the scene folder; its name is the scene id.
        label_map: ``scannetv2-labels.combined.tsv``; None searches scene_dir, its parent
            and grandparent.
        align: map the points by the scene's ``axisAlignment`` (identity when ``<scene>.txt``
            has none) and compute the boxes in that frame.

    Returns:
        :class:`ScanNetScene`: points (P, 3) float32 metres, colors (P, 3) uint8, semantic
        (P,) int64 SCANNET20 / IGNORE_LABEL, instance (P,) int32, boxes (M, 6) float32,
        box_classes (M,) SCANNET18 index, box_instances (M,) int32, axis_alignment, aligned,
        nyu40 (P,) int64 raw vertex labels.
    """
    root = Path(scene_dir)
    name = root.resolve().name
    where = f"ScanNet scene {root}"
    tsv = find_label_map(root, label_map, where, needed_for="needs the label map")
    category_to_nyu = read_category_map(tsv)

    mesh_path = root / f"{name}_vh_clean_2.ply"
    mesh = _read_ply(mesh_path, ("x", "y", "z", "red", "green", "blue"))
    points = np.stack([mesh["x"], mesh["y"], mesh["z"]], axis=1).astype(np.float32)
    axis = read_axis_alignment(root / f"{name}.txt")
    if align and axis is not None:
        points = apply_transform(axis, points).astype(np.float32)
    colors = np.stack([mesh["red"], mesh["green"], mesh["blue"]], axis=1).astype(np.uint8)
    p = len(points)

    labels_path = root / f"{name}_vh_clean_2.labels.ply"
    nyu = _read_ply(labels_path, ("label",))["label"].astype(np.int64)
    if len(nyu) != p:
        raise ReaderError(f"{labels_path}: {len(nyu)} vertices, {mesh_path} has {p}")
    semantic = apply_lut(nyu, nyu40_to_scannet20_lut())

    segs_path = root / f"{name}_vh_clean_2.0.010000.segs.json"
    try:
        seg = np.asarray(_read_json(segs_path, "segIndices"), dtype=np.int64)
    except (TypeError, ValueError) as e:
        raise ReaderError(f"{segs_path}: segIndices must be integers ({e})") from e
    if seg.shape != (p,) or (p and seg.min() < 0):
        raise ReaderError(
            f"{segs_path}: {seg.size} segment indices (need {p} non-negative "
            f"ones, one per vertex of {mesh_path})"
        )

    agg_path = root / f"{name}.aggregation.json"
    seg_to_inst = np.zeros(int(seg.max()) + 1 if p else 1, dtype=np.int32)
    inst_class: dict[int, int] = {}
    nyu_lut = nyu40_to_scannet20_lut()
    for n, group in enumerate(_read_json(agg_path, "segGroups")):
        try:
            inst_id = int(group["objectId"]) + 1
            label = str(group["label"]).strip()
            segments = np.asarray(group["segments"], dtype=np.int64)
        except (KeyError, TypeError, ValueError) as e:
            raise ReaderError(
                f"{agg_path}: segGroups[{n}] needs objectId, label and segments ({e})"
            ) from e
        segments = segments[(segments >= 0) & (segments < len(seg_to_inst))]
        seg_to_inst[segments] = inst_id
        nyu_id = category_to_nyu.get(label, 0)
        sem = int(nyu_lut[nyu_id]) if 0 < nyu_id <= 40 else -1
        inst_class[inst_id] = int(SEMANTIC_TO_OBJECT[sem]) if sem >= 0 else -1
    instance = seg_to_inst[seg] if p else np.zeros(0, dtype=np.int32)

    boxes, box_classes, box_instances = [], [], []
    for inst_id, cls in sorted(inst_class.items()):
        mask = instance == inst_id
        if cls < 0 or not mask.any():
            continue
        pts = points[mask]
        boxes.append(np.concatenate([pts.min(axis=0), pts.max(axis=0)]))
        box_classes.append(cls)
        box_instances.append(inst_id)
    return ScanNetScene(
        name=name,
        points=points,
        colors=colors,
        semantic=semantic,
        instance=instance.astype(np.int32),
        boxes=np.asarray(boxes, dtype=np.float32).reshape(-1, 6),
        box_classes=np.asarray(box_classes, dtype=np.int64),
        box_instances=np.asarray(box_instances, dtype=np.int32),
        axis_alignment=axis,
        aligned=bool(align and axis is not None),
        nyu40=nyu,
    )
