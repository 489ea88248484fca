"""The one preprocessing path: sampling, labels at the right pixels, image resizing."""

from __future__ import annotations

import numpy as np
import torch

from online3d.data.frame import Frame
from online3d.data.preprocess import PreprocessConfig, collate, preprocess_frame
from online3d.geometry.camera import backproject_depth, project_to_pixels


def frame(h: int = 24, w: int = 32, index: int = 3) -> Frame:
    rng = np.random.default_rng(0)
    depth = rng.uniform(0.5, 3.0, (h, w)).astype(np.float32)
    depth[:4] = 0  # invalid rows
    T = np.eye(4)
    T[:3, 3] = (1.0, 2.0, 0.5)
    sem = (np.arange(h * w) % 7).reshape(h, w).astype(np.int64)
    rgb = rng.integers(0, 255, (h, w, 3), dtype=np.uint8)
    K = np.array([[30.0, 0, (w - 1) / 2], [0, 30.0, (h - 1) / 2], [0, 0, 1]])
    return Frame(rgb=rgb, depth=depth, K=K, T_wc=T, index=index, semantic=sem)


def test_sampling_is_deterministic_and_points_match_pixels():
    f = frame()
    cfg = PreprocessConfig(num_points=100)
    a, b = preprocess_frame(f, cfg), preprocess_frame(f, cfg)
    assert len(a.points) == 100 and torch.equal(a.points, b.points)
    c = preprocess_frame(f, cfg, np.random.default_rng(5))
    assert not torch.equal(a.points, c.points)
    pts, pix = backproject_depth(f.depth, f.K, f.T_wc)
    lookup = {tuple(p): i for i, p in enumerate(pix.tolist())}
    for p, (u, v), lab, col in zip(a.points, a.pixels.long().tolist(), a.labels, a.colors,
                                   strict=True):  # fmt: skip
        i = lookup[(v, u)]
        assert np.allclose(p.numpy(), pts[i], atol=1e-5)
        assert lab == f.semantic[v, u]
        assert np.allclose(col.numpy(), f.rgb[v, u] / 255.0)
    everything = preprocess_frame(f, PreprocessConfig(num_points=10_000))
    assert len(everything.points) == (f.depth > 0.1).sum()


def test_resized_image_keeps_projection_consistent():
    f = frame(h=24, w=32)
    inp = preprocess_frame(f, PreprocessConfig(num_points=200, image_size=(16, 12)))
    assert inp.image.shape == (12, 16, 3)
    uvz = project_to_pixels(inp.points, inp.K, inp.T_wc)
    expect = (inp.pixels + 0.5) * 0.5 - 0.5  # same pixel in the half-size image
    assert torch.allclose(uvz[:, :2], expect, atol=1e-3)
    b = collate([inp, preprocess_frame(f, PreprocessConfig(num_points=50, image_size=(16, 12)))])
    assert b.images.shape == (2, 12, 16, 3) and b.batch.tolist().count(1) == 50
