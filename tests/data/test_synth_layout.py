"""SynthRooms layouts: classes, placement rules, non-overlap, scan path (no rendering)."""

from __future__ import annotations

import numpy as np
import pytest

from online3d.data.classes import SCANNET18
from online3d.data.synth import shapes as sh
from online3d.data.synth import storage as st
from online3d.data.synth.generate import SynthConfig, SynthScene
from online3d.data.synth.primitives import CYL, object_boxes, pack
from online3d.data.synth.recipes import ROOM_TYPES, room_type_of, sample_layout

WALL_CLASSES = {
    "bed",
    "sofa",
    "cabinet",
    "bookshelf",
    "refrigerator",
    "counter",
    "desk",
    "toilet",
    "bathtub",
}


@pytest.fixture(scope="module")
def layouts():
    return [sample_layout(0, i) for i in range(20)]


def _objects(layout):
    return [o for o in layout.objects if o.instance > 0]


def test_all_18_classes_occur_across_20_layouts(layouts):
    seen = set()
    for lay in layouts:
        objs = _objects(lay)
        assert 10 <= len(objs) <= 30, (lay.room_type, len(objs))
        assert 3.0 <= lay.size[0] <= 9.0 and 3.0 <= lay.size[1] <= 9.0, lay.size
        assert sorted(o.instance for o in objs) == list(range(1, len(objs) + 1))
        seen |= {o.cls for o in objs}
    assert seen == set(SCANNET18), set(SCANNET18) - seen
    assert {lay.room_type for lay in layouts} == set(ROOM_TYPES)


def test_room_types_cycle_in_blocks_of_six():
    for seed in (0, 7):
        for block in range(3):
            types = {room_type_of(seed, 6 * block + k) for k in range(6)}
            assert types == set(ROOM_TYPES)


def test_wall_classes_touch_a_wall(layouts):
    n = 0
    for lay in layouts:
        Lx, Ly, _ = lay.size
        prims = pack(lay.objects)
        lo, hi = object_boxes(prims, len(lay.objects))
        for k, o in enumerate(lay.objects):
            if o.cls in WALL_CLASSES and o.support == 0:
                gap = min(lo[k, 0], lo[k, 1], Lx - hi[k, 0], Ly - hi[k, 1])
                assert -1e-6 <= gap < 0.05, (lay.room_type, o.cls, gap)
                n += 1
    assert n > 50


def _raster(prims, rows, cell, shape):
    """Grid cells (2 cm) covered by the xy shadow of the given primitives (brute force)."""
    gx, gy = np.meshgrid(
        (np.arange(shape[0]) + 0.5) * cell, (np.arange(shape[1]) + 0.5) * cell, indexing="ij"
    )
    mask = np.zeros(shape, dtype=bool)
    for q in rows:
        dx, dy = gx - prims.center[q, 0], gy - prims.center[q, 1]
        if prims.kind[q] == CYL:
            mask |= np.hypot(dx, dy) <= prims.half[q, 0]
        else:
            c, s = np.cos(prims.yaw[q]), np.sin(prims.yaw[q])
            lx, ly = c * dx + s * dy, -s * dx + c * dy
            mask |= (np.abs(lx) <= prims.half[q, 0]) & (np.abs(ly) <= prims.half[q, 1])
    return mask


def test_furniture_footprints_do_not_overlap(layouts):
    cell = 0.02
    for lay in layouts[:12]:
        prims = pack(lay.objects)
        shape = (int(lay.size[0] / cell) + 1, int(lay.size[1] / cell) + 1)
        cover = np.zeros(shape, dtype=np.int64)
        for k, o in enumerate(lay.objects):
            if o.instance == 0 or o.footprint is None:
                continue
            cover += _raster(prims, np.nonzero(prims.obj == k)[0], cell, shape)
        assert cover.max() <= 1, (lay.room_type, int((cover > 1).sum()))


def test_stacked_objects_rest_on_their_support(layouts):
    n = 0
    for lay in layouts:
        prims = pack(lay.objects)
        by_inst = {o.instance: k for k, o in enumerate(lay.objects) if o.instance > 0}
        for k, o in enumerate(lay.objects):
            if o.support == 0:
                continue
            a = np.nonzero(prims.obj == k)[0]
            b = np.nonzero(prims.obj == by_inst[o.support])[0]
            lo = np.maximum(prims.lo[a][:, None], prims.lo[b][None])
            hi = np.minimum(prims.hi[a][:, None], prims.hi[b][None])
            vol = np.prod(np.clip(hi - lo, 0, None), axis=-1)
            assert vol.max() < 1e-7, (o.cls, lay.objects[by_inst[o.support]].cls, vol.max())
            n += 1
    assert n >= 5


def test_camera_path_stays_in_free_space():
    config = SynthConfig(frames=300)
    for i in range(8):
        scene = SynthScene.sample(1, i, config)
        Lx, Ly, Lz = scene.room_size
        T = scene.poses
        pos = T[:, :3, 3]
        assert np.all((pos[:, 2] >= 1.2) & (pos[:, 2] <= 1.8))
        assert pos[:, 0].min() > 0.4 and pos[:, 1].min() > 0.4
        assert pos[:, 0].max() < Lx - 0.4 and pos[:, 1].max() < Ly - 0.4
        fwd = T[:, :3, 2]
        pitch = np.degrees(np.arcsin(fwd[:, 2]))
        assert pitch.min() >= -40.01 and pitch.max() <= -9.99
        turn = np.degrees(np.arccos(np.clip(np.sum(fwd[1:] * fwd[:-1], axis=1), -1, 1)))
        assert turn.max() < 6.0
        step = np.linalg.norm(np.diff(pos, axis=0), axis=1)
        assert step.max() < 0.03 and step.mean() > 0.005
        prims = scene.prims
        for k, o in enumerate(scene.layout.objects):
            if o.instance == 0 or (o.footprint is None and o.support == 0):
                continue
            rows = np.nonzero(prims.obj == k)[0]
            lo, hi = prims.lo[rows].min(axis=0), prims.hi[rows].max(axis=0)
            inside = np.all((pos[:, :2] > lo[:2] - 0.1) & (pos[:, :2] < hi[:2] + 0.1), axis=1)
            assert not inside.any(), (scene.name, o.cls)


def test_confusable_classes_share_size_ranges():
    rng = np.random.default_rng(0)
    tab = [sh.table(rng, "dining").H for _ in range(150)]
    desk = [sh.desk(rng).H for _ in range(150)]
    cnt = [st.counter(rng).H for _ in range(150)]
    assert min(desk) < max(tab) and min(tab) < max(desk)
    assert max(cnt) - min(desk) < 0.3
    tall = {
        "cabinet": [st.cabinet(rng, "wardrobe").H for _ in range(100)],
        "bookshelf": [st.bookshelf(rng).H for _ in range(100)],
        "refrigerator": [st.refrigerator(rng, False).H for _ in range(100)],
    }
    lo = max(min(v) for v in tall.values())
    hi = min(max(v) for v in tall.values())
    assert hi - lo > 0.1, {k: (min(v), max(v)) for k, v in tall.items()}


def test_layout_is_deterministic_per_seed_and_index():
    a, b, c = sample_layout(3, 4), sample_layout(3, 4), sample_layout(4, 4)
    pa, pb, pc = pack(a.objects), pack(b.objects), pack(c.objects)
    assert np.array_equal(pa.center, pb.center) and np.array_equal(pa.mat_a, pb.mat_a)
    assert len(pa) != len(pc) or not np.allclose(pa.center, pc.center)
