"""Reconstructed scenes (the offline models' training clouds) against the scene ground truth."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import cKDTree

from online3d.data import reconstruct as rec_mod
from online3d.data.preprocess import PreprocessConfig
from online3d.data.reconstruct import (
    cache_dir,
    offline_training_scenes,
    reconstruct_scene,
    thin_to_voxels,
)
from online3d.data.synth import SynthConfig, generate_dataset, load_synth_scene

CFG = SynthConfig(frames=6, width=80, height=60, point_spacing=0.04)


@pytest.fixture(scope="module")
def scene_dir(tmp_path_factory):
    return generate_dataset(tmp_path_factory.mktemp("r"), 1, 3, CFG, progress=False)[0]


def test_thin_to_voxels_keeps_the_first_point_of_each_voxel():
    pts = np.array([[0.01, 0.01, 0.01], [0.5, 0.5, 0.5], [0.015, 0.0, 0.019], [0.03, 0, 0]])
    assert thin_to_voxels(pts, 0.02).tolist() == [0, 1, 3]
    assert thin_to_voxels(np.zeros((0, 3)), 0.02).tolist() == []
    rng = np.random.default_rng(0)
    many = rng.uniform(0, 1, (5000, 3))
    keep = thin_to_voxels(many, 0.1)
    keys = np.floor(many / 0.1).astype(int)
    assert len(np.unique(keys[keep], axis=0)) == len(keep) == len(np.unique(keys, axis=0))


def test_reconstruction_agrees_with_the_ground_truth_cloud(scene_dir):
    rec = reconstruct_scene(scene_dir, PreprocessConfig(num_points=2000), voxel=0.02)
    gt = load_synth_scene(scene_dir)
    assert len(rec.points) > 1000 and rec.colors.dtype == np.uint8
    keys = np.floor(rec.points / 0.02).astype(np.int64)
    assert len(np.unique(keys, axis=0)) == len(keys)  # one point per voxel
    d, nn = cKDTree(gt.points).query(rec.points)
    near = (d < 0.05) & (rec.semantic >= 0)
    assert near.mean() > 0.8
    assert (rec.semantic[near] == gt.semantic[nn[near]]).mean() > 0.95
    assert np.array_equal(rec.boxes, gt.boxes) and np.array_equal(rec.box_classes, gt.box_classes)
    seen = set(np.unique(rec.instance[rec.instance > 0]).tolist())
    assert seen <= set(gt.box_instances.tolist()) | set(np.unique(gt.instance).tolist())


def test_offline_sources(scene_dir):
    cfg = PreprocessConfig(num_points=500)
    (mesh,) = offline_training_scenes([scene_dir], "mesh", cfg, progress=False)
    (rec,) = offline_training_scenes([scene_dir], "reconstructed", cfg, progress=False)
    assert len(mesh.points) == len(load_synth_scene(scene_dir).points) != len(rec.points)
    with pytest.raises(ValueError, match="offline_source"):
        offline_training_scenes([scene_dir], "fused", cfg, progress=False)


def _same(a, b) -> bool:
    return a.name == b.name and all(
        np.array_equal(getattr(a, f), getattr(b, f))
        for f in ("points", "colors", "semantic", "instance", "boxes", "box_classes",
                  "box_instances")
    )  # fmt: skip


def test_reconstruction_cache_hits_and_invalidates(tmp_path, monkeypatch):
    scenes = generate_dataset(tmp_path / "data", 3, 4, CFG, progress=False)
    cfg = PreprocessConfig(num_points=500)
    cache = tmp_path / "cache"
    fresh = [reconstruct_scene(d, cfg) for d in scenes]
    # every rank's starting point gives the scenes in their own order
    for start in (0, 1, 2):
        got = offline_training_scenes(scenes, "reconstructed", cfg, progress=False,
                                      cache=cache, start=start)  # fmt: skip
        assert all(_same(g, f) for g, f in zip(got, fresh, strict=True))
    assert len(list(cache.glob("*.npz"))) == 3

    calls = []

    def counting(*args, **kwargs):
        calls.append(Path(args[0]).name)
        return reconstruct_scene(*args, **kwargs)

    monkeypatch.setattr(rec_mod, "reconstruct_scene", counting)
    got = offline_training_scenes(scenes, "reconstructed", cfg, progress=False, cache=cache)
    assert calls == [] and all(_same(g, f) for g, f in zip(got, fresh, strict=True))

    # another setting, an edited frame, a damaged cache file: reconstructed again
    offline_training_scenes(scenes[:1], "reconstructed", cfg, voxel=0.04, progress=False,
                            cache=cache)  # fmt: skip
    assert calls == [scenes[0].name]
    frame = sorted(p for p in scenes[1].rglob("*") if p.is_file())[0]
    os.utime(frame, ns=(frame.stat().st_atime_ns, frame.stat().st_mtime_ns + 10**9))
    (bad,) = [p for p in cache.glob(f"{scenes[2].name}-*.npz")]
    bad.write_bytes(bad.read_bytes()[:200])  # a zip cut short
    calls.clear()
    got = offline_training_scenes(scenes, "reconstructed", cfg, progress=False,
                                  cache=str(cache))  # fmt: skip
    assert calls == [scenes[1].name, scenes[2].name]
    assert all(_same(g, f) for g, f in zip(got, fresh, strict=True))
    assert not list(cache.glob("*.tmp"))


def test_reconstruction_cache_folder_from_the_environment(monkeypatch, tmp_path):
    monkeypatch.setenv("ONLINE3D_CACHE", "off")
    assert cache_dir() is None
    monkeypatch.setenv("ONLINE3D_CACHE", str(tmp_path))
    assert cache_dir() == tmp_path / "reconstructed"
    monkeypatch.delenv("ONLINE3D_CACHE")
    assert cache_dir() == Path.home() / ".cache" / "online3d" / "reconstructed"
