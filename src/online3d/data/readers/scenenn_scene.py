"""Scene-level SceneNN ground truth from the labelled mesh ``<scene>.ply`` and ``<scene>.xml``.

``<scene>.ply``: vertices ``x y z``, ``red green blue`` (uchar) and ``label`` (the annotation
id, 0 = none), faces (ignored); ASCII or binary. ``<scene>.xml``: ``<annotation>`` with one
``<label id=".." nyu_class=".." text=".." color="r g b" .../>`` per annotated object.

Instances: the k-th ``<label>`` of the XML (k = 1, 2, ...) is instance k, on the vertices
whose ``label`` equals its id (instance 0: label 0 or an id the XML does not list). Classes:
``nyu_class`` is a NYU40 class name (case, ``_`` / ``-`` and spaces ignored; the aliases of
:data:`NYU40_ALIASES` such as SceneNN's ``prop`` and ``fridge`` accepted); its NYU40 id maps to
SCANNET20 (``semantic``) and on to SCENENN16 (``semantic16``). Names that are not NYU40
classes leave their vertices unlabelled and are listed in one warning (and in
``unknown_classes``). Boxes: axis-aligned min / max of the vertices of each instance whose
class is one of the 18 object classes. Points are in the mesh's world frame, the frame of
``trajectory.log``.
"""

from __future__ import annotations

import re
import warnings
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from online3d.data.classes import (
    SCENENN16_FROM_SCANNET20,
    SEMANTIC_TO_OBJECT,
    apply_lut,
    nyu40_to_scannet20_lut,
)
from online3d.data.readers.common import ReaderError
from online3d.data.scene import SceneGroundTruth
from online3d.optional import require

NYU40: tuple[str, ...] = (
    "wall", "floor", "cabinet", "bed", "chair", "sofa", "table", "door", "window",
    "bookshelf", "picture", "counter", "blinds", "desk", "shelves", "curtain", "dresser",
    "pillow", "mirror", "floor mat", "clothes", "ceiling", "books", "refridgerator",
    "television", "paper", "towel", "shower curtain", "box", "whiteboard", "person",
    "night stand", "toilet", "sink", "lamp", "bathtub", "bag", "otherstructure",
    "otherfurniture", "otherprop",
)  # fmt: skip
"""NYU40 class names; the name at position i has NYU40 id i + 1 (NYU's own spelling)."""

NYU40_ALIASES = {
    "refrigerator": 24,
    "fridge": 24,
    "prop": 40,
    "structure": 38,
    "furniture": 39,
    "bookshelves": 10,
    "shelf": 15,
    "nightstand": 32,
    "tv": 25,
    "floormat": 20,
}
"""Other spellings met in annotations -> NYU40 id (keys normalised as :func:`_norm`)."""


def _norm(name: str) -> str:
    return re.sub(r"[\s_\-]+", " ", name.strip().lower())


_BY_NAME = {_norm(n): i + 1 for i, n in enumerate(NYU40)}
_BY_NAME.update({k.replace(" ", ""): v for k, v in list(_BY_NAME.items())})
_BY_NAME.update(NYU40_ALIASES)


def nyu40_id(name: str) -> int:
    """NYU40 id (1..40) of a class name, 0 when it is not a NYU40 name or alias."""
    key = _norm(name)
    return _BY_NAME.get(key, _BY_NAME.get(key.replace(" ", ""), 0))


@dataclass(frozen=True)
class SceneNNLabel:
    """One ``<label>`` of the XML: its id, ``nyu_class``, ``text`` and NYU40 id (0 unknown)."""

    id: int
    nyu_class: str
    text: str
    nyu40: int


def read_annotation_xml(path: Path) -> list[SceneNNLabel]:
    """The ``<label>`` elements of a SceneNN annotation file, in file order.

    Raises:
        ReaderError: missing file, malformed XML, or a label without a numeric ``id``.
    """
    try:
        root = ET.parse(path).getroot()
    except FileNotFoundError as e:
        raise ReaderError(f"{path}: annotation file not found (SceneNN ships <scene>.xml)") from e
    except ET.ParseError as e:
        raise ReaderError(f"{path}: malformed XML ({e}); re-download the annotation") from e
    except OSError as e:
        raise ReaderError(f"{path}: cannot read ({e})") from e
    labels, seen = [], set()
    for el in root.iter("label"):
        raw = (el.get("id") or "").strip()
        if not raw.isdigit():
            raise ReaderError(f"{path}: <label> without a numeric id (id={raw!r})")
        lid = int(raw)
        if lid in seen:
            raise ReaderError(f"{path}: label id {lid} appears twice")
        seen.add(lid)
        cls = (el.get("nyu_class") or "").strip()
        labels.append(SceneNNLabel(lid, cls, (el.get("text") or "").strip(), nyu40_id(cls)))
    if not labels:
        raise ReaderError(f"{path}: no <label id=... nyu_class=...> element (root <{root.tag}>)")
    return labels


def read_scenenn_mesh(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Vertices of a SceneNN mesh: (P, 3) float32 metres, (P, 3) uint8 RGB, (P,) int64 label.

    Raises:
        ReaderError: missing, unreadable or truncated file, or a missing vertex property.
    """
    ply = require("plyfile", "reading SceneNN meshes")
    try:
        v = ply.PlyData.read(str(path))["vertex"].data
    except FileNotFoundError as e:
        raise ReaderError(f"{path}: mesh not found (SceneNN ships <scene>.ply)") from e
    except (ply.PlyParseError, KeyError, ValueError, EOFError, OSError) as e:
        raise ReaderError(f"{path}: not a readable PLY mesh ({e})") from e
    needed = ("x", "y", "z", "red", "green", "blue", "label")
    missing = [k for k in needed if k not in v.dtype.names]
    if missing:
        raise ReaderError(f"{path}: vertex property {', '.join(missing)} missing")
    pts = np.stack([v["x"], v["y"], v["z"]], axis=1).astype(np.float32)
    rgb = np.stack([v["red"], v["green"], v["blue"]], axis=1).astype(np.uint8)
    return pts, rgb, np.asarray(v["label"]).astype(np.int64)


@dataclass(frozen=True, eq=False)
class SceneNNScene(SceneGroundTruth):
    """:class:`SceneGroundTruth` plus SceneNN's ids: ``label_id`` (P,) int64 annotation id
    per vertex, ``nyu40`` (P,) int64 NYU40 id (0 unknown / none), ``labels`` the XML entries
    (instance k = ``labels[k - 1]``) and ``unknown_classes`` (names not in NYU40)."""

    label_id: np.ndarray | None = None
    nyu40: np.ndarray | None = None
    labels: tuple[SceneNNLabel, ...] = ()
    unknown_classes: tuple[str, ...] = ()

    @property
    def semantic16(self) -> np.ndarray:
        """(P,) int64 SCENENN16 index per vertex (IGNORE_LABEL outside the 16 classes)."""
        return apply_lut(self.semantic, SCENENN16_FROM_SCANNET20)


def load_scenenn_scene(scene_dir: str | Path, warn: bool = True) -> SceneNNScene:
    """Ground truth of ``scene_dir/<scene>.ply`` + ``<scene>.xml`` (module docstring).

    Args:
        scene_dir: the scene folder (its name is the scene id, e.g. ``015``).
        warn: warn once about ``nyu_class`` names that are not NYU40 classes.
    """
    d = Path(scene_dir)
    name = d.resolve().name
    labels = read_annotation_xml(d / f"{name}.xml")
    pts, rgb, label_id = read_scenenn_mesh(d / f"{name}.ply")
    table_size = max(max(lab.id for lab in labels), int(label_id.max(initial=0))) + 1
    inst_of = np.zeros(table_size, dtype=np.int32)
    nyu_of = np.zeros(table_size, dtype=np.int64)
    for k, lab in enumerate(labels, start=1):
        inst_of[lab.id] = k
        nyu_of[lab.id] = lab.nyu40
    ok = label_id >= 0
    instance = np.zeros(len(pts), dtype=np.int32)
    nyu40 = np.zeros(len(pts), dtype=np.int64)
    instance[ok], nyu40[ok] = inst_of[label_id[ok]], nyu_of[label_id[ok]]
    semantic = apply_lut(nyu40, nyu40_to_scannet20_lut())
    unknown = tuple(sorted({lab.nyu_class for lab in labels if lab.nyu40 == 0}))
    if unknown and warn:
        warnings.warn(
            f"{d / f'{name}.xml'}: nyu_class {', '.join(map(repr, unknown))} not NYU40 class "
            "names: their vertices are left unlabelled",
            stacklevel=2,
        )
    boxes, classes, insts = [], [], []
    lut = nyu40_to_scannet20_lut()
    for k, lab in enumerate(labels, start=1):
        cls = SEMANTIC_TO_OBJECT[lut[lab.nyu40]] if lab.nyu40 and lut[lab.nyu40] >= 0 else -1
        sel = pts[instance == k]
        if cls < 0 or not len(sel):
            continue
        boxes.append(np.r_[sel.min(0), sel.max(0)])
        classes.append(int(cls))
        insts.append(k)
    return SceneNNScene(
        name=name,
        points=pts,
        colors=rgb,
        semantic=semantic,
        instance=instance,
        boxes=np.array(boxes, dtype=np.float32).reshape(-1, 6),
        box_classes=np.array(classes, dtype=np.int64),
        box_instances=np.array(insts, dtype=np.int32),
        label_id=label_id,
        nyu40=nyu40,
        labels=tuple(labels),
        unknown_classes=unknown,
    )
