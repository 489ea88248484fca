"""SynthRooms' look-alike (context) mode: one grammar per confusable group, layout unchanged."""

from __future__ import annotations

import numpy as np
import pytest

from online3d.data.synth.generate import SynthConfig, SynthScene
from online3d.data.synth.lookalike import GROUPS, lookalike
from online3d.data.synth.primitives import TEX_GLASS, SceneObject
from online3d.data.synth.recipes import ROOM_TYPES, sample_layout
from online3d.data.synth.shapes import parts_bounds

SEED = 3
INDICES = range(len(ROOM_TYPES))  # one block of six scenes holds every room type


@pytest.fixture(scope="module")
def pairs() -> list[tuple]:
    return [(sample_layout(SEED, i), sample_layout(SEED, i, lookalikes=True)) for i in INDICES]


def _object(cls: str, like: SceneObject) -> SceneObject:
    """An object of class ``cls`` with the parts, pose and size of ``like``."""
    meta = {"kind": cls, "size": like.meta["size"]}
    return SceneObject(cls, 1, like.position, like.yaw, like.parts, None, 0, 0, meta)


def test_group_grammar_does_not_depend_on_the_class(pairs):
    """Given the size and the random stream, every class of a group gets the same parts."""
    normal, _ = pairs[0]
    template = next(o for o in normal.objects if o.cls == "desk" or o.cls == "table")
    for group in ("top", "box"):
        classes = [c for c, g in GROUPS.items() if g == group]
        built = [lookalike(_object(c, template), np.random.default_rng(7)).parts for c in classes]
        assert all(b == built[0] for b in built[1:]), group
        assert built[0] != template.parts
    window = next(o for lay, _ in pairs for o in lay.objects if o.cls == "window")
    picture = next(o for lay, _ in pairs for o in lay.objects if o.cls == "picture")
    mats = []
    for ob in (window, picture, _object("door", window)):
        out = lookalike(ob, np.random.default_rng(5))
        assert [p.center for p in out.parts] == [p.center for p in ob.parts]  # geometry kept
        mats.append({p.material for p in out.parts})
    assert mats[0] == mats[2]  # the same parts painted as a door or as a window: same result
    assert len(mats[0]) <= 2 and len(mats[1]) <= 2  # one panel material, one frame material


def test_layout_is_kept_and_only_group_parts_change(pairs):
    rebuilt = set()
    for normal, alike in pairs:
        assert (normal.room_type, normal.size) == (alike.room_type, alike.size)
        np.testing.assert_array_equal(normal.loop, alike.loop)
        assert normal.light == alike.light
        assert len(normal.objects) == len(alike.objects)
        for a, b in zip(normal.objects, alike.objects, strict=True):
            key = lambda o: (o.cls, o.instance, o.position, o.yaw, o.footprint, o.wall, o.support)  # noqa: E731
            assert key(a) == key(b)
            if a.instance == 0:
                continue  # shell and clutter: clutter may differ where a rebuilt neighbour hides it
            if a.cls not in GROUPS:
                assert a.parts == b.parts, a.cls
                continue
            lo_a, hi_a = parts_bounds(a.parts)
            lo_b, hi_b = parts_bounds(b.parts)
            np.testing.assert_allclose(lo_b, lo_a, atol=1e-6, err_msg=a.meta["kind"])
            np.testing.assert_allclose(hi_b, hi_a, atol=1e-6, err_msg=a.meta["kind"])
            if a.parts != b.parts:
                rebuilt.add(a.cls)
    assert rebuilt == set(GROUPS), rebuilt  # every group class occurs and is rebuilt


def test_no_glass_and_one_panel_material_in_lookalike_windows(pairs):
    windows = [o for _, lay in pairs for o in lay.objects if o.cls == "window"]
    assert windows
    for w in windows:
        mats = {p.material for p in w.parts}
        assert len(mats) == 2
        assert all(m.kind != TEX_GLASS and m.dropout == 0.0 for m in mats)


def test_scene_boxes_are_those_of_the_normal_mode():
    normal = SynthScene.sample(SEED, 3, SynthConfig(frames=2))
    alike = SynthScene.sample(SEED, 3, SynthConfig(frames=2, lookalikes=True))
    b0, c0, i0 = normal.boxes()
    b1, c1, i1 = alike.boxes()
    np.testing.assert_array_equal(c0, c1)
    np.testing.assert_array_equal(i0, i1)
    np.testing.assert_allclose(b1, b0, atol=1e-6)
    assert alike.config.lookalikes and not normal.config.lookalikes
