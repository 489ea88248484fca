"""SynthRooms rendering: labels vs scene points, boxes, geometry conventions, sensor model."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from online3d.data.classes import SCANNET20
from online3d.data.frame import IGNORE_LABEL
from online3d.data.synth.generate import SynthConfig, SynthScene
from online3d.data.synth.sensor import SensorModel, depth_sigma, jitter_pose, measure_depth
from online3d.geometry.camera import backproject_depth, backproject_frame, project_points

CLEAN = SynthConfig(frames=16, width=160, height=120, depth_noise=False, dropout=False)


@pytest.fixture(scope="module")
def scene():
    s = SynthScene.sample(0, 1, CLEAN)  # a bathroom: small, many classes
    views = [s.render(f) for f in range(0, 16, 3)]
    return s, s.ground_truth(), views


def test_pixel_labels_agree_with_scene_points(scene):
    s, gt, views = scene
    tree = cKDTree(gt.points)
    agree = total = 0
    for v in views:
        pts, pix = backproject_depth(v.depth_exact, s.K, v.T_true)
        lab = v.label20[pix[:, 0], pix[:, 1]]
        keep = lab != IGNORE_LABEL
        d, i = tree.query(pts[keep], distance_upper_bound=0.03)
        ok = np.isfinite(d)
        agree += int(np.sum(gt.semantic[i[ok]] == lab[keep][ok]))
        total += int(keep.sum())
    assert total > 0.8 * len(views) * 160 * 120
    assert agree / total >= 0.98, agree / total


def test_boxes_hold_their_instances(scene):
    s, gt, views = scene
    assert len(gt.boxes) == len(s.objects) >= 10
    for b, c, inst in zip(gt.boxes, gt.box_classes, gt.box_instances, strict=True):
        mine = gt.points[gt.instance == inst]
        assert len(mine) > 0, inst
        assert np.all(mine >= b[:3] - 1e-4) and np.all(mine <= b[3:] + 1e-4)
        assert set(gt.semantic[gt.instance == inst]) == {int(c) + 2}
    seen = 0
    for v in views:
        pts, pix = backproject_depth(v.depth_exact, s.K, v.T_true)
        ins = v.instance[pix[:, 0], pix[:, 1]]
        for b, inst in zip(gt.boxes, gt.box_instances, strict=True):
            p = pts[ins == inst]
            if len(p):
                seen += 1
                assert np.all(p >= b[:3] - 0.01) and np.all(p <= b[3:] + 0.01), inst
    assert seen >= 10


def test_frames_follow_the_frame_conventions(scene):
    s, gt, _ = scene
    Lz = s.room_size[2]
    frames = list(s.frames())
    assert len(frames) == 16
    K = frames[0].K
    assert np.allclose(K, [[145.0, 0, 79.5], [0, 145.0, 59.5], [0, 0, 1]])
    n_floor = 0
    for fr in frames[::2]:
        assert fr.rgb.shape == (120, 160, 3) and fr.semantic.shape == (120, 160)
        pts, pix = backproject_frame(fr)
        lab = fr.semantic[pix[:, 0], pix[:, 1]]
        floor = lab == SCANNET20.index("floor")
        n_floor += int(floor.sum())
        if floor.any():  # the floor is the plane z = 0 (z up)
            assert np.abs(pts[floor, 2]).max() < 2e-3
        ceil = lab == IGNORE_LABEL
        if ceil.any():
            assert np.abs(pts[ceil, 2] - Lz).max() < 2e-3
        walls = pts[lab == 0]
        Lx, Ly, _ = s.room_size
        dwall = np.min(
            np.abs(np.stack([walls[:, 0], walls[:, 1], walls[:, 0] - Lx, walls[:, 1] - Ly], 1)),
            axis=1,
        )
        assert np.quantile(dwall, 0.95) < 0.02  # wall pixels lie on the wall planes
    assert n_floor > 1000


def test_scene_points_project_onto_their_pixels(scene):
    s, gt, views = scene
    hits = agree = 0
    for v in views:
        uv, z = project_points(gt.points, s.K, v.T_true)
        ui, vi = np.rint(uv[:, 0]).astype(int), np.rint(uv[:, 1]).astype(int)
        ok = (z > 0.1) & (ui >= 0) & (ui < 160) & (vi >= 0) & (vi < 120)
        ui, vi, z, sem = ui[ok], vi[ok], z[ok], gt.semantic[ok]
        visible = np.abs(v.depth_exact[vi, ui] - z) < 0.01
        hits += int(visible.sum())
        agree += int(np.sum(v.label20[vi[visible], ui[visible]] == sem[visible]))
    assert hits > 10000
    assert agree / hits > 0.97


def test_rgb_is_registered_with_label_edges(scene):
    _, _, views = scene
    ratios = []
    for v in views:
        g = v.rgb.astype(np.float64).mean(axis=2)
        grad = np.abs(np.diff(g, axis=1))
        edge = v.instance[:, 1:] != v.instance[:, :-1]
        edge |= v.label20[:, 1:] != v.label20[:, :-1]
        if edge.sum() > 50:
            ratios.append(grad[edge].mean() / grad[~edge].mean())
    assert len(ratios) >= 3 and np.median(ratios) > 2.0, ratios


def test_sensor_noise_grows_with_distance_and_holes_appear():
    rng = np.random.default_rng(0)
    z = np.repeat(np.linspace(0.1, 7.0, 400)[:, None], 400, axis=1).astype(np.float32)
    cos = np.ones_like(z)
    cos[:, :20] = np.cos(np.radians(85))  # grazing
    drop = np.zeros_like(z)
    drop[:, 380:] = 1.0  # glass
    out = measure_depth(z, cos, drop, rng, SensorModel(edge_dropout=0.0))
    zc = z[:, 0]
    assert np.all(out[zc > 5.0] == 0) and np.all(out[zc < 0.3] == 0)
    assert np.all(out[:, :20] == 0) and np.all(out[:, 380:] == 0)
    mid = out[:, 20:380]
    frac_missing = np.mean(mid[(zc > 0.4) & (zc < 4.9)] == 0)
    assert 0.003 < frac_missing < 0.03
    stds = []
    for a, b in ((0.6, 1.0), (2.0, 2.5), (4.0, 4.8)):
        rows = (zc > a) & (zc < b)
        res = (mid[rows] - z[rows, 20:380])[mid[rows] > 0]
        expected = depth_sigma(z[rows, 20:380][mid[rows] > 0])
        stds.append(res.std())
        assert abs(res.std() / np.sqrt(np.mean(expected**2)) - 1) < 0.1
    assert stds[0] < stds[1] < stds[2]


def test_measured_depth_is_close_to_exact_depth():
    s = SynthScene.sample(0, 1, SynthConfig(frames=16, width=160, height=120))
    v = s.render(1)
    ok = v.depth > 0
    assert 0.8 < ok.mean() < 0.999
    err = np.abs(v.depth[ok] - v.depth_exact[ok])
    assert np.all(err < 6 * depth_sigma(v.depth_exact[ok]) + 1e-4)
    clean = SynthScene.sample(0, 1, CLEAN).render(1)
    assert np.array_equal(clean.depth, clean.depth_exact)
    assert np.array_equal(clean.depth_exact, v.depth_exact)
    # labels are those of the noise-free render, also where the sensor measured nothing
    assert np.array_equal(v.label20, clean.label20)
    assert np.sum(v.label20[~ok] >= 0) > 20


def test_pose_jitter_perturbs_only_written_poses():
    base = SynthConfig(frames=40, width=32, height=24)
    a = SynthScene.sample(0, 2, base)
    b = SynthScene.sample(0, 2, SynthConfig(frames=40, width=32, height=24, pose_jitter=0.01))
    va, vb = a.render(5), b.render(5)
    assert np.array_equal(va.T_wc, va.T_true) and np.array_equal(va.T_true, vb.T_true)
    assert np.array_equal(va.depth, vb.depth)
    rng = np.random.default_rng(0)
    d = np.array([jitter_pose(np.eye(4), rng, 0.01)[:3, 3] for _ in range(500)])
    assert abs(d.std() - 0.01) < 0.002
    assert np.linalg.norm(vb.T_wc[:3, 3] - vb.T_true[:3, 3]) > 1e-4
