"""SynthRooms with per-scene stream lengths (``frames_max``)."""

from __future__ import annotations

import pytest

from online3d.data.synth.generate import SynthConfig, SynthScene


def test_lengths_are_drawn_per_scene_in_range_and_repeatable():
    cfg = SynthConfig(frames=3, frames_max=9, width=16, height=12, point_spacing=0.5)
    lengths = [SynthScene.sample(4, i, cfg).config.frames for i in range(12)]
    assert all(3 <= n <= 9 for n in lengths)
    assert len(set(lengths)) > 2  # not one length for all
    again = [SynthScene.sample(4, i, cfg).config.frames for i in range(12)]
    assert again == lengths
    scene = SynthScene.sample(4, 0, cfg)
    assert scene.config.frames_max is None and len(scene.poses) == lengths[0]
    assert sum(1 for _ in scene.frames()) == lengths[0]


def test_fixed_length_scenes_are_unchanged_by_the_option():
    fixed = SynthScene.sample(4, 1, SynthConfig(frames=5, width=16, height=12, point_spacing=0.5))
    assert fixed.config.frames == 5 and len(fixed.poses) == 5


def test_frames_max_below_frames_is_refused():
    with pytest.raises(ValueError, match="frames_max"):
        SynthConfig(frames=10, frames_max=4)
