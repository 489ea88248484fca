"""SynthRooms scans: large objects are never whole in one view; objects recur across frames."""

from __future__ import annotations

import numpy as np

from online3d.data.classes import SCANNET20
from online3d.data.synth.generate import SynthConfig, SynthScene
from online3d.geometry.camera import in_image, project_points

LARGE = {"bed", "sofa", "counter"}
"""Classes whose instances longer than 1.6 m must not fit into one view."""


def _in_view_fraction(points: np.ndarray, K: np.ndarray, T: np.ndarray, w: int, h: int) -> float:
    uv, z = project_points(points, K, T)
    return float(np.mean(in_image(uv, z, h, w)))


def test_large_objects_are_never_whole_in_one_view():
    config = SynthConfig(frames=300, width=160, height=120, point_spacing=0.05)
    checked = recurring = 0
    for index in (0, 3, 2, 5):  # living room, bedroom, kitchen, studio
        s = SynthScene.sample(0, index, config)
        pts, inst, sem = s.cloud["points"], s.cloud["instance"], s.cloud["label20"]
        walls = pts[sem == SCANNET20.index("wall")]
        for T in s.poses[::10]:
            assert _in_view_fraction(walls, s.K, T, 160, 120) < 0.5
        for o in s.objects:
            if o.cls not in LARGE:
                continue
            mine = pts[inst == o.instance]
            if np.max(mine.max(axis=0)[:2] - mine.min(axis=0)[:2]) < 1.6:
                continue  # a short counter or a two-seat sofa may fit in a view
            frac = np.array([_in_view_fraction(mine, s.K, T, 160, 120) for T in s.poses[::5]])
            seen = frac > 0.05
            if not seen.any():  # a 300-frame scan covers part of a large room
                continue
            assert np.mean(frac[seen] < 0.98) >= 0.8, (s.name, o.cls, np.round(frac[seen], 2))
            checked += 1
            recurring += int(seen.sum() >= 3)
    assert checked >= 4 and recurring >= 0.75 * checked, (checked, recurring)


def test_objects_are_seen_in_several_frames():
    config = SynthConfig(frames=300, width=64, height=48, point_spacing=0.05)
    s = SynthScene.sample(0, 3, config)
    counts: dict[int, int] = {}
    for f in range(0, 300, 6):
        ids, n = np.unique(s.render(f).instance, return_counts=True)
        for i in ids[(ids > 0) & (n >= 4)]:
            counts[int(i)] = counts.get(int(i), 0) + 1
    assert len(counts) >= 0.6 * len(s.objects), (len(counts), len(s.objects))
    multi = sum(c >= 3 for c in counts.values())
    assert multi >= 0.8 * len(counts), counts
