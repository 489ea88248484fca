"""SynthRooms in SceneNN's layout: what ``online3d prepare scenenn`` reads.

Layout of ``out_dir``::

    <scene>/<scene>.ply          vertices x y z float, red green blue uchar, label uint
                                 (annotation id, 0 = none), an empty face list; binary
    <scene>/<scene>.xml          <annotation> with one <label id nyu_class text color .../>
    <scene>/image/image00001.png colour (1-based numbers, 5 digits)
    <scene>/depth/depth00001.png uint16 millimetres, 0 = invalid
    <scene>/trajectory.log       per frame: "k k k+1" then the 4x4 camera-to-world matrix

Scenes are named ``NNN`` (3 digits, SceneNN style: ``100 + index``). The world is the
generator's (z-up, metres). Images are rendered with SceneNN's intrinsics scaled to the
configured size (:func:`scenenn_intrinsics`; exactly :data:`SCENENN_K` at 640x480), so at
640x480 ``prepare scenenn`` needs no ``--intrinsics``; at other sizes pass the printed ones.

Annotation ids are deliberately neither contiguous nor in instance order
(:func:`annotation_id`): object ``i`` (instance i = 1..M) gets ``1000 - 7 i``; the walls,
floor and ceiling (instance 0 in the generator) are annotated too, as SceneNN annotates
them, with ids 2001 / 2002 / 2022 and classes ``wall`` / ``floor`` / ``ceiling``. Object
classes are written with their NYU40 spelling where SceneNN's differs from SCANNET20's
(``refridgerator``), and ``prop`` is used for nothing (the generator has no such class).
"""

from __future__ import annotations

from pathlib import Path
from xml.sax.saxutils import quoteattr

import numpy as np
from PIL import Image
from tqdm import tqdm

from online3d.data.classes import SCANNET20
from online3d.data.readers.scenenn import SCENENN_K, SCENENN_SIZE
from online3d.data.synth import writer as wr
from online3d.data.synth.generate import SynthConfig, SynthScene
from online3d.data.synth.render import RayCaster
from online3d.fileio import atomic_path, atomic_write_text
from online3d.geometry.camera import scale_intrinsics
from online3d.optional import require

STRUCTURE_IDS = {1: 2001, 2: 2002, 22: 2022}
"""NYU40 id of wall / floor / ceiling -> its annotation id."""


def annotation_id(instance: int | np.ndarray) -> int | np.ndarray:
    """SceneNN annotation id of generator object ``instance`` (1..M; an int or an array)."""
    return 1000 - 7 * instance


def scenenn_intrinsics(width: int, height: int) -> np.ndarray:
    """(3, 3) SceneNN intrinsics scaled from 640x480 to ``width`` x ``height`` (pixel centres
    at integer coordinates)."""
    w0, h0 = SCENENN_SIZE
    return scale_intrinsics(SCENENN_K, width / w0, height / h0)


def sample_scenenn_scene(seed: int, index: int, config: SynthConfig) -> SynthScene:
    """Scene ``index`` of ``seed`` rendered with :func:`scenenn_intrinsics` instead of the
    generator's own K (the layout and the scan path are the generator's)."""
    scene = SynthScene.sample(seed, index, config)
    cfg = scene.config
    scene.K = scenenn_intrinsics(cfg.width, cfg.height)
    scene._caster = RayCaster(scene.prims, scene.K, cfg.width, cfg.height)
    scene.name = f"{100 + int(index):03d}"
    return scene


def _class_name(label20: int) -> str:
    name = SCANNET20[label20]
    return "refridgerator" if name == "refrigerator" else name


def _annotation_xml(scene: SynthScene) -> str:
    rng = np.random.default_rng([scene.seed, scene.index, 11])
    rows = [(STRUCTURE_IDS[k], c, c) for k, c in ((1, "wall"), (2, "floor"), (22, "ceiling"))]
    for o in scene.objects:
        rows.append((annotation_id(o.instance), _class_name(o.label20), f"{o.cls} {o.instance}"))
    lines = ['<?xml version="1.0" encoding="utf-8"?>', "<!-- synthrooms, SceneNN layout -->"]
    lines.append("<annotation>")
    for lid, cls, text in sorted(rows, key=lambda r: -r[0] % 97):  # not in id order
        color = " ".join(str(int(c)) for c in rng.integers(0, 256, 3))
        lines.append(
            f"  <label  id={quoteattr(str(lid))} color={quoteattr(color)} "
            f'text={quoteattr(text)} nyu_class={quoteattr(cls)} aabbox="0 0 0 0 0 0" />'
        )
    lines.append("</annotation>")
    return "\n".join(lines) + "\n"


def vertex_annotation_ids(scene: SynthScene) -> np.ndarray:
    """(P,) uint32 annotation id of every generator scene point (0: unannotated)."""
    c = scene.cloud
    ids = np.zeros(len(c["points"]), dtype=np.uint32)
    obj = c["instance"] > 0
    ids[obj] = annotation_id(c["instance"][obj].astype(np.int64))
    for nyu, lid in STRUCTURE_IDS.items():
        ids[~obj & (c["nyu40"] == nyu)] = lid
    return ids


def _trajectory_log(poses: list[np.ndarray]) -> str:
    out = []
    for k, T in enumerate(poses):
        out.append(f"{k} {k} {k + 1}")
        out += ["  ".join(f"{float(v):.12g}" for v in row) for row in T]
    return "\n".join(out) + "\n"


def write_scenenn_scene(scene: SynthScene, scenes_dir: str | Path, progress: bool = False) -> Path:
    """Write one scene as SceneNN ships it (module docstring); returns its folder."""
    d = Path(scenes_dir) / scene.name
    for sub in ("image", "depth"):
        (d / sub).mkdir(parents=True, exist_ok=True)
    poses = []
    for f in tqdm(range(scene.config.frames), desc=scene.name, disable=not progress, leave=False):
        v = scene.render(f)
        Image.fromarray(v.rgb).save(d / "image" / f"image{f + 1:05d}.png", compress_level=1)
        wr.write_png16(d / "depth" / f"depth{f + 1:05d}.png", np.rint(v.depth * 1000.0))
        poses.append(v.T_wc)
    atomic_write_text(d / "trajectory.log", _trajectory_log(poses))
    c = scene.cloud
    vert = np.empty(
        len(c["points"]),
        dtype=[(k, "f4") for k in "xyz"] + [(k, "u1") for k in ("red", "green", "blue")]
        + [("label", "u4")],
    )  # fmt: skip
    for i, k in enumerate("xyz"):
        vert[k] = c["points"][:, i]
    for i, k in enumerate(("red", "green", "blue")):
        vert[k] = c["colors"][:, i]
    vert["label"] = vertex_annotation_ids(scene)
    faces = np.empty(0, dtype=[("vertex_indices", "i4", (3,))])
    ply = require("plyfile", "writing SceneNN-format meshes")
    with atomic_path(d / f"{scene.name}.ply") as tmp:
        ply.PlyData(
            [ply.PlyElement.describe(vert, "vertex"), ply.PlyElement.describe(faces, "face")],
            text=False,
        ).write(str(tmp))
    atomic_write_text(d / f"{scene.name}.xml", _annotation_xml(scene))
    return d


def generate_scenenn_dataset(
    out_dir: str | Path,
    scenes: int,
    seed: int,
    config: SynthConfig | None = None,
    progress: bool = True,
) -> list[Path]:
    """Write scenes ``0..scenes-1`` of ``seed`` in SceneNN's layout; returns their folders
    (``out_dir/100``, ``out_dir/101``, ...)."""
    if not 1 <= scenes <= 900 or seed < 0:
        raise ValueError(
            f"generate_scenenn_dataset: need 1 <= scenes <= 900 and seed >= 0, got {scenes}, {seed}"
        )
    config = config or SynthConfig(width=SCENENN_SIZE[0], height=SCENENN_SIZE[1])
    paths = []
    for i in tqdm(range(scenes), desc="scenes", disable=not progress or scenes == 1):
        scene = sample_scenenn_scene(seed, i, config)
        paths.append(write_scenenn_scene(scene, out_dir, progress=progress))
    return paths


def prepare_hint(config: SynthConfig) -> str:
    """What ``online3d synth --layout scenenn`` adds to its last line: the prepare command,
    with the ``--intrinsics`` of the written size when it is not SceneNN's 640x480."""
    hint = ", SceneNN layout (run `online3d prepare scenenn`"
    if (config.width, config.height) != SCENENN_SIZE:
        K = scenenn_intrinsics(config.width, config.height)
        hint += " --intrinsics " + " ".join(
            f"{v:.10g}" for v in (K[0, 0], K[1, 1], K[0, 2], K[1, 2])
        )
    return hint + ")"
