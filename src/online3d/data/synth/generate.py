"""SynthRooms: procedural labelled RGB-D scans of indoor rooms (the project's data set).

``SynthScene.sample(seed, index, config)`` builds scene ``index`` of ``seed`` (a room, its
objects, lights and a hand-held scan path; everything depends on (seed, index) and the config
only); ``frames()`` renders its posed RGB-D frames in memory, ``ground_truth()`` gives the
labelled scene points and object boxes. ``generate_dataset`` writes scenes in the ScanNet export
layout (see :mod:`online3d.data.synth.writer`); ``online3d synth`` is
:mod:`online3d.data.synth.command`. Instance ids: objects are 1..M; walls, floor and ceiling
are 0 (none).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator
from dataclasses import asdict, dataclass, field
from functools import cached_property
from pathlib import Path

import numpy as np
from tqdm import tqdm

from online3d.data.classes import SCANNET18, SEMANTIC_TO_OBJECT
from online3d.data.frame import IGNORE_LABEL, Frame
from online3d.data.scene import SceneGroundTruth
from online3d.data.synth import writer as wr
from online3d.data.synth.preview import write_preview
from online3d.data.synth.primitives import PrimitiveSet, SceneObject, object_boxes, pack
from online3d.data.synth.recipes import Layout, sample_layout
from online3d.data.synth.render import RayCaster, surface_rgb
from online3d.data.synth.sensor import (
    SENSOR_PROFILES,
    SensorModel,
    camera_rgb,
    jitter_color,
    jitter_pose,
    measure_depth,
)
from online3d.data.synth.surface import scene_cloud
from online3d.data.synth.trajectory import scan_path


@dataclass(frozen=True)
class SynthConfig:
    """Generation settings (frames, image size, sensor model, scene point density).

    Attributes:
        frames, width, height: scan length and image size (pixels).
        frames_max: when set, each scene's length is drawn uniformly in
            ``frames .. frames_max`` (from the scene's seed and index only), so a data set
            holds streams of different lengths.
        pose_jitter: std (metres / radians) of the noise on the *written* poses; 0 = exact.
        depth_noise: add distance-dependent Gaussian depth noise.
        dropout: drop depth (0) out of range, at grazing angles, on glass, at depth edges and
            at random (``dropout_rate``); labels are written regardless.
        fx, fy: focal lengths in pixels at 320 x 240; they scale with the image size, and the
            principal point is the image centre ((W - 1) / 2, (H - 1) / 2).
        min_depth, max_depth: sensor range, metres; grazing_deg: largest incidence angle.
        rgb_noise: colour noise std, 8-bit levels.
        speed: (min, max) camera speed in metres per frame (one loop if it fits).
        point_spacing: grid spacing of the scene point cloud, metres.
        jpeg_quality: quality of the colour JPEGs.
        lookalikes: the context mode: tables / desks / counters, cabinets / bookshelves /
            refrigerators and doors / windows / pictures are built by one grammar per
            group, so their class is told only by extent, placement and context
            (:mod:`online3d.data.synth.lookalike`); the layout is the same as without.
        sensor_profile: the depth / colour sensor profile
            (:data:`~online3d.data.synth.sensor.SENSOR_PROFILES`: ``kinect``, the model
            every data set so far used; ``structured-light``; ``stereo``), or ``mixed``:
            each scene draws one of the three from its seed and index. Layout, trajectory
            and labels do not depend on it.
    """

    frames: int = 300
    frames_max: int | None = None
    width: int = 320
    height: int = 240
    pose_jitter: float = 0.0
    depth_noise: bool = True
    dropout: bool = True
    fx: float = 290.0
    fy: float = 290.0
    min_depth: float = 0.3
    max_depth: float = 5.0
    grazing_deg: float = 78.0
    dropout_rate: float = 0.01
    rgb_noise: float = 2.0
    speed: tuple[float, float] = field(default=(0.01, 0.02))
    point_spacing: float = 0.02
    jpeg_quality: int = 90
    lookalikes: bool = False
    sensor_profile: str = "kinect"

    def __post_init__(self) -> None:
        if self.sensor_profile not in (*SENSOR_PROFILES, "mixed"):
            raise ValueError(
                f"SynthConfig: sensor profile {self.sensor_profile!r} unknown; use one of "
                f"{', '.join([*SENSOR_PROFILES, 'mixed'])}"
            )
        if self.frames < 1 or self.width < 8 or self.height < 8:
            raise ValueError(
                f"SynthConfig: need frames >= 1 and an image of at least 8x8, got "
                f"frames={self.frames}, {self.width}x{self.height}"
            )
        if self.frames_max is not None and self.frames_max < self.frames:
            raise ValueError(
                f"SynthConfig: frames_max ({self.frames_max}) must be >= frames ({self.frames})"
            )
        if self.pose_jitter < 0 or self.point_spacing <= 0:
            raise ValueError(
                f"SynthConfig: pose_jitter must be >= 0 and point_spacing > 0, got "
                f"{self.pose_jitter}, {self.point_spacing}"
            )

    def K(self) -> np.ndarray:
        """(3, 3) float64 intrinsics for width x height."""
        return np.array(
            [
                [self.fx * self.width / 320.0, 0.0, (self.width - 1) / 2.0],
                [0.0, self.fy * self.height / 240.0, (self.height - 1) / 2.0],
                [0.0, 0.0, 1.0],
            ]
        )

    def sensor(self, profile: str | None = None) -> SensorModel:
        """The sensor model of ``profile`` (default ``sensor_profile``; ``mixed`` is resolved
        per scene by :class:`SynthScene`, so it needs a named profile here)."""
        name = self.sensor_profile if profile is None else profile
        if name not in SENSOR_PROFILES:
            raise ValueError(f"SynthConfig.sensor: give one of {list(SENSOR_PROFILES)}, got "
                             f"{name!r}")  # fmt: skip
        return SensorModel(
            self.depth_noise,
            self.dropout,
            self.min_depth,
            self.max_depth,
            self.grazing_deg,
            self.dropout_rate,
            rgb_noise=self.rgb_noise,
            pose_jitter=self.pose_jitter,
            **SENSOR_PROFILES[name],
        )


@dataclass(frozen=True, eq=False)
class SynthView:
    """One rendered frame with everything the writer needs.

    Attributes: rgb (H, W, 3) uint8; depth (H, W) float32 measured metres (0 = none);
    depth_exact (H, W) float32 noise-free metres (0 = nothing hit); label20 (H, W) int64
    SCANNET20 / IGNORE_LABEL; nyu40 (H, W) uint16 raw label ids; instance (H, W) int32;
    T_true, T_wc (4, 4) exact and written (possibly jittered) camera-to-world poses.
    """

    index: int
    rgb: np.ndarray
    depth: np.ndarray
    depth_exact: np.ndarray
    label20: np.ndarray
    nyu40: np.ndarray
    instance: np.ndarray
    T_true: np.ndarray
    T_wc: np.ndarray


class SynthScene:
    """One SynthRooms scene; build with :meth:`sample`."""

    def __init__(self, seed: int, index: int, config: SynthConfig, layout: Layout) -> None:
        self.seed, self.index, self.config, self.layout = seed, index, config, layout
        self.name = f"synth_s{seed}_{index:04d}"
        self.prims: PrimitiveSet = pack(layout.objects)
        self.poses = scan_path(
            np.random.default_rng([seed, index, 4]),
            layout.loop,
            config.frames,
            config.speed,
            layout.size[:2],
        )
        self.K = config.K()
        self.sensor_profile = config.sensor_profile
        if self.sensor_profile == "mixed":
            names = list(SENSOR_PROFILES)
            pick = np.random.default_rng([seed, index, 7]).integers(len(names))
            self.sensor_profile = names[int(pick)]
        self._caster = RayCaster(self.prims, self.K, config.width, config.height)

    @classmethod
    def sample(cls, seed: int, index: int, config: SynthConfig | None = None) -> SynthScene:
        """Scene ``index`` of ``seed`` (seed, index >= 0); depends on nothing else but config.

        With ``config.frames_max`` set, the scene's length is drawn first (and the scene gets
        a config with that fixed ``frames``); without it, a scene is the same as before.
        """
        config = config or SynthConfig()
        if config.frames_max is not None:
            rng = np.random.default_rng([seed, index, 5])
            n = int(rng.integers(config.frames, config.frames_max + 1))
            config = dataclasses.replace(config, frames=n, frames_max=None)
        return cls(int(seed), int(index), config, sample_layout(seed, index, config.lookalikes))

    @property
    def room_type(self) -> str:
        return self.layout.room_type

    @property
    def room_size(self) -> tuple[float, float, float]:
        return self.layout.size

    @property
    def objects(self) -> list[SceneObject]:
        """The labelled objects (instances 1..M), in instance order."""
        return [o for o in self.layout.objects if o.instance > 0]

    def render(self, f: int) -> SynthView:
        """Render frame ``f`` (0 <= f < frames)."""
        if not 0 <= f < self.config.frames:
            raise IndexError(f"{self.name}: frame {f} outside 0..{self.config.frames - 1}")
        T = self.poses[f]
        hits = self._caster.cast(T)
        h, w = hits.depth.shape
        m = hits.prim >= 0
        pid = hits.prim[m]
        rays = hits.dirs[m].astype(np.float64)
        pts = hits.origin + rays * hits.depth[m, None].astype(np.float64)
        rgb, normals = surface_rgb(self.prims, pid, pts, self.layout.light)
        lin = np.zeros((h, w, 3))
        lin[m] = rgb
        cos_inc = np.zeros((h, w))
        cos_inc[m] = np.abs(np.einsum("ij,ij->i", normals, rays)) / np.linalg.norm(rays, axis=1)
        drop = np.zeros((h, w))
        drop[m] = self.prims.mat_dropout[pid]
        sensor = self.config.sensor(self.sensor_profile)
        noise_rng = np.random.default_rng([self.seed, self.index, 2, f])
        profile_rng = np.random.default_rng([self.seed, self.index, 6, f])
        depth = measure_depth(hits.depth, cos_inc, drop, noise_rng, sensor, float(self.K[0, 0]),
                              profile_rng)  # fmt: skip
        label20 = np.full((h, w), IGNORE_LABEL, dtype=np.int64)
        label20[m] = self.prims.label20[pid]
        nyu40 = np.zeros((h, w), dtype=np.uint16)
        nyu40[m] = self.prims.nyu40[pid]
        inst = np.zeros((h, w), dtype=np.int32)
        inst[m] = self.prims.instance[pid]
        T_wc = jitter_pose(
            T, np.random.default_rng([self.seed, self.index, 3, f]), self.config.pose_jitter
        )
        rgb = jitter_color(camera_rgb(lin, noise_rng, sensor), profile_rng, sensor.color_jitter)
        return SynthView(f, rgb, depth, hits.depth, label20, nyu40, inst, T, T_wc)

    def frames(self) -> Iterator[Frame]:
        """The scan as validated Frames (semantic = SCANNET20 index, instance 0 = none)."""
        for f in range(self.config.frames):
            v = self.render(f)
            yield Frame(
                rgb=v.rgb,
                depth=v.depth,
                K=self.K,
                T_wc=v.T_wc,
                index=f,
                semantic=v.label20,
                instance=v.instance,
                source=self.name,
            )

    @cached_property
    def cloud(self) -> dict[str, np.ndarray]:
        """Labelled scene points (see :func:`online3d.data.synth.surface.scene_cloud`)."""
        return scene_cloud(
            self.prims, self.layout.size, self.layout.light, self.config.point_spacing
        )

    def boxes(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Object boxes (M, 6) float64 (xmin, ymin, zmin, xmax, ymax, zmax), SCANNET18 classes
        (M,) int64 and instance ids (M,) int32, in instance order."""
        lo, hi = object_boxes(self.prims, len(self.layout.objects))
        rows = [i for i, o in enumerate(self.layout.objects) if o.instance > 0]
        rows.sort(key=lambda i: self.layout.objects[i].instance)
        boxes = np.concatenate([lo[rows], hi[rows]], axis=1).reshape(-1, 6)
        cls = np.array(
            [SEMANTIC_TO_OBJECT[self.layout.objects[i].label20] for i in rows], dtype=np.int64
        )
        inst = np.array([self.layout.objects[i].instance for i in rows], dtype=np.int32)
        return boxes, cls, inst

    def ground_truth(self) -> SceneGroundTruth:
        """Scene points (semantic as SCANNET20 indices) and object boxes."""
        c = self.cloud
        boxes, cls, inst = self.boxes()
        return SceneGroundTruth(
            self.name,
            c["points"],
            c["colors"],
            c["label20"].copy(),
            c["instance"],
            boxes.astype(np.float32),
            cls,
            inst,
        )

    def manifest(self) -> dict:
        """The per-scene manifest (``<scene>_manifest.json``)."""
        boxes, cls, inst = self.boxes()
        objs = [
            {
                "instance": int(i),
                "class": SCANNET18[int(c)],
                "class18": int(c),
                "nyu40": int(self.prims.nyu40[self.prims.instance == i][0]),
                "box": [round(float(v), 6) for v in b],
            }
            for b, c, i in zip(boxes, cls, inst, strict=True)
        ]
        return {
            "schema_version": wr.SCHEMA_VERSION,
            "scene": self.name,
            "seed": self.seed,
            "index": self.index,
            "room_type": self.room_type,
            "sensor": self.sensor_profile,
            "room_size": [round(float(v), 6) for v in self.room_size],
            "frames": self.config.frames,
            "width": self.config.width,
            "height": self.config.height,
            "instance_zero": "none (wall, floor, ceiling)",
            "objects": objs,
        }


def write_scene(
    scene: SynthScene, out_dir: Path, preview: bool = False, progress: bool = True
) -> Path:
    """Write one scene folder under ``out_dir``; returns its path."""
    d = Path(out_dir) / scene.name
    for sub in ("color", "depth", "pose", "intrinsic", "label-filt", "instance-filt"):
        (d / sub).mkdir(parents=True, exist_ok=True)
    K4 = np.eye(4)
    K4[:3, :3] = scene.K
    wr.write_matrix(d / "intrinsic" / "intrinsic_depth.txt", K4)
    wr.write_matrix(d / "intrinsic" / "intrinsic_color.txt", K4)
    n = scene.config.frames
    shown = sorted({int(n * (k + 0.5) / 4) for k in range(4)})
    views = []
    for f in tqdm(range(n), desc=scene.name, disable=not progress, leave=False):
        v = scene.render(f)
        wr.write_frame_files(
            d, f, v.rgb, v.depth, v.T_wc, v.nyu40, v.instance, scene.config.jpeg_quality
        )
        if preview and f in shown:
            views.append((v.rgb, v.depth, v.label20))
    c = scene.cloud
    wr.write_ply(d / f"{scene.name}_scene.ply", c["points"], c["colors"], c["nyu40"], c["instance"])
    wr.write_json(d / f"{scene.name}_manifest.json", scene.manifest())
    if preview:
        boxes, cls, _ = scene.boxes()
        write_preview(
            d / "preview.png",
            views,
            c["points"],
            c["label20"],
            boxes,
            cls,
            scene.poses[:, :2, 3],
            f"{scene.name}  {scene.room_type}  {len(cls)} objects",
        )
    return d


def generate_dataset(
    out_dir: str | Path,
    scenes: int,
    seed: int,
    config: SynthConfig | None = None,
    preview: bool = False,
    progress: bool = True,
) -> list[Path]:
    """Write ``scenes`` scenes (indices 0..scenes-1 of ``seed``) in the ScanNet layout.

    Returns:
        The scene folders, in index order.
    """
    if scenes < 1 or seed < 0:
        raise ValueError(f"generate_dataset: need scenes >= 1 and seed >= 0, got {scenes}, {seed}")
    config = config or SynthConfig()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    wr.write_label_tsv(out / wr.LABEL_TSV)
    paths = []
    for i in tqdm(range(scenes), desc="scenes", disable=not progress or scenes == 1):
        paths.append(write_scene(SynthScene.sample(seed, i, config), out, preview, progress))
    cfg = {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(config).items()}
    wr.write_json(
        out / "manifest.json",
        {
            "schema_version": wr.SCHEMA_VERSION,
            "generator": "synthrooms",
            "seed": int(seed),
            "width": config.width,
            "height": config.height,
            "frames": config.frames,
            "scenes": [p.name for p in paths],
            "config": cfg,
        },
    )
    return paths
