"""Reconstructed scenes (the offline models' training clouds) against the scene ground truth."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from online3d.data.preprocess import PreprocessConfig
from online3d.data.reconstruct import offline_training_scenes, reconstruct_scene, thin_to_voxels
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
