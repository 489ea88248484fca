"""SynthRooms sensor profiles: inverse-depth noise and steps, occlusion shadows, blob holes,
colour jitter, and that the default ``kinect`` streams do not change with them."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from online3d.data.synth.generate import SynthConfig, SynthScene
from online3d.data.synth.sensor import (
    SENSOR_PROFILES,
    SensorModel,
    blob_holes,
    disparity_depth,
    jitter_color,
    measure_depth,
    occlusion_shadow,
)

SMALL = SynthConfig(frames=12, width=96, height=72)


def _naive_shadow(depth: np.ndarray, fx: float, baseline: float) -> np.ndarray:
    """Reference: pixel (r, c) is hidden when any pixel q > c of its row is nearer by at
    least (q - c) / (fx b) in inverse depth (every q of the row, no reach limit)."""
    fb = fx * baseline
    h, w = depth.shape
    inv = np.where(depth > 0, 1.0 / np.where(depth > 0, depth, 1.0), 0.0)
    out = np.zeros(depth.shape, dtype=bool)
    for r in range(h):
        for c in range(w):
            if depth[r, c] <= 0:
                continue
            q = np.arange(c + 1, w)
            out[r, c] = bool(np.any(inv[r, q] - inv[r, c] >= (q - c) / fb))
    return out


def test_disparity_steps_and_noise_grow_as_depth_squared():
    z = np.repeat(np.linspace(0.5, 4.5, 200)[:, None], 300, axis=1)
    step = 0.125 / 43.5
    exact = disparity_depth(z, np.random.default_rng(0), SensorModel(inverse_step=step))
    # without noise: the nearest inverse-depth step, exactly
    assert np.allclose(exact, 1.0 / (np.maximum(np.rint(1.0 / z / step), 1) * step))
    levels = np.unique(np.round(1.0 / exact / step, 6))
    assert np.allclose(levels, np.rint(levels))
    m = SensorModel(inverse_sigma=0.003)
    noisy = disparity_depth(z, np.random.default_rng(1), m)
    for a, b in ((0.9, 1.1), (1.9, 2.1), (3.9, 4.1)):
        rows = (z[:, 0] > a) & (z[:, 0] < b)
        err = (noisy[rows] - z[rows]) / z[rows] ** 2
        assert abs(err.std() / 0.003 - 1) < 0.1, (a, err.std())
    holes = z.copy()
    holes[:5] = 0
    assert np.all(disparity_depth(holes, np.random.default_rng(2), m)[:5] == 0)


def test_occlusion_shadow_matches_the_naive_reference():
    rng = np.random.default_rng(3)
    depth = rng.uniform(1.5, 4.0, size=(6, 80))
    depth[:, 30:45] = 0.8  # a near object
    depth[2, 60:70] = 1.0
    depth[4, 5:8] = 0  # no return
    fx, b = 60.0, 0.075
    got = occlusion_shadow(depth, fx, b)
    assert np.array_equal(got, _naive_shadow(depth, fx, b))
    # the band left of the near object: fx b (1/0.8 - 1/z) pixels wide, at least 1 pixel
    assert got[:, 25:30].any() and not got[:, 30:45].any()


def test_occlusion_shadow_band_width_on_a_step():
    depth = np.full((4, 120), 2.0)
    depth[:, 60:] = 1.0  # nearer surface to the right of column 60
    fx, b = 290.0, 0.075
    got = occlusion_shadow(depth, fx, b)
    width = int(np.floor(fx * b * (1 / 1.0 - 1 / 2.0)))  # 10 pixels
    assert np.all(got[:, 60 - width : 60]) and not got[:, : 60 - width].any()
    assert not got[:, 60:].any()
    assert not occlusion_shadow(depth, fx, 0.0).any()


def test_blob_holes_count_and_determinism():
    assert not blob_holes((40, 50), np.random.default_rng(0), 0.0, 0.05).any()
    a = blob_holes((120, 160), np.random.default_rng(5), 6.0, 0.05)
    b = blob_holes((120, 160), np.random.default_rng(5), 6.0, 0.05)
    assert np.array_equal(a, b) and 0 < a.mean() < 0.2
    big = np.mean([blob_holes((120, 160), np.random.default_rng(s), 6.0, 0.05).mean()
                   for s in range(20)])  # fmt: skip
    small = np.mean([blob_holes((120, 160), np.random.default_rng(s), 1.0, 0.05).mean()
                     for s in range(20)])  # fmt: skip
    assert big > 3 * small


def test_color_jitter_is_the_identity_at_zero_and_changes_frames_otherwise():
    rgb = np.random.default_rng(0).integers(0, 256, size=(20, 30, 3), dtype=np.uint8)
    assert jitter_color(rgb, np.random.default_rng(1), 0.0) is rgb
    out = [jitter_color(rgb, np.random.default_rng(s), 1.0) for s in range(5)]
    assert all(o.dtype == np.uint8 and o.shape == rgb.shape for o in out)
    means = [o.reshape(-1, 3).mean(0) for o in out]
    assert np.ptp([m[0] for m in means]) > 2.0  # brightness / white balance vary
    ratio = [m[0] / m[2] for m in means]
    assert np.ptp(ratio) > 0.02  # the channel balance varies too


def test_disparity_profile_on_a_wall():
    z = np.full((120, 160), 2.0, dtype=np.float32)
    cos, drop = np.ones_like(z), np.zeros_like(z)
    m = dataclasses.replace(SensorModel(**SENSOR_PROFILES["stereo"]), blob_rate=0.0,
                            dropout_rate=0.0)  # fmt: skip
    out = measure_depth(z, cos, drop, np.random.default_rng(0), m, 145.0)
    assert np.all(out > 0)
    err = out - z
    assert abs(err.std() / (m.inverse_sigma * 4.0) - 1) < 0.15
    assert len(np.unique(out)) < 30  # depth comes in steps


def test_profiles_change_only_the_sensor():
    kinect = SynthScene.sample(0, 3, SMALL)
    again = SynthScene.sample(0, 3, dataclasses.replace(SMALL, sensor_profile="kinect"))
    for name in ("structured-light", "stereo"):
        other = SynthScene.sample(0, 3, dataclasses.replace(SMALL, sensor_profile=name))
        assert other.sensor_profile == name
        for f in (0, 7):
            a, b, k2 = kinect.render(f), other.render(f), again.render(f)
            assert np.array_equal(a.depth, k2.depth) and np.array_equal(a.rgb, k2.rgb)
            assert np.array_equal(a.depth_exact, b.depth_exact)
            assert np.array_equal(a.label20, b.label20) and np.array_equal(a.T_wc, b.T_wc)
            assert not np.array_equal(a.depth, b.depth) and not np.array_equal(a.rgb, b.rgb)
            assert np.mean(b.depth == 0) > np.mean(a.depth == 0)  # shadows and holes


def test_kinect_measurement_ignores_the_profile_generator():
    """The default profile adds nothing to the model and never draws from the profile's
    generator, so its streams are those written before profiles existed."""
    kinect = SMALL.sensor("kinect")
    assert kinect == SensorModel(rgb_noise=SMALL.rgb_noise, pose_jitter=SMALL.pose_jitter)
    rng = np.random.default_rng(0)
    z = rng.uniform(0.2, 6.0, size=(40, 60)).astype(np.float32)
    z[:, 30:] = 1.0  # a depth step, so a shadow would show if one were cast
    cos, drop = np.ones_like(z), np.zeros_like(z)
    plain = measure_depth(z, cos, drop, np.random.default_rng(1), kinect)
    other = np.random.default_rng(9)
    with_profile_rng = measure_depth(z, cos, drop, np.random.default_rng(1), kinect, 290.0, other)
    assert np.array_equal(plain, with_profile_rng)
    assert other.random() == np.random.default_rng(9).random()  # nothing drawn from it


def test_mixed_draws_a_profile_per_scene_and_the_manifest_says_which():
    cfg = dataclasses.replace(SMALL, sensor_profile="mixed")
    picks = [SynthScene.sample(4, i, cfg).sensor_profile for i in range(12)]
    assert set(picks) == set(SENSOR_PROFILES)
    assert picks == [SynthScene.sample(4, i, cfg).sensor_profile for i in range(12)]
    assert SynthScene.sample(4, 0, cfg).manifest()["sensor"] == picks[0]
    with pytest.raises(ValueError, match="sensor profile 'lidar' unknown"):
        SynthConfig(sensor_profile="lidar")
