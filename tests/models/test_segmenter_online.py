"""The online segmenter's defining properties on a short SynthRooms stream.

Zero-init (adapters inserted untrained = SV), streaming step-by-step = clip forward,
bounded memory, bad frames skipped without side effects, pause / resume.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from online3d.config import AdapterConfig, ImageNetConfig, SegmenterConfig
from online3d.data.preprocess import PreprocessConfig, collate, preprocess_frame
from online3d.data.synth.generate import SynthConfig, SynthScene
from online3d.factory.models import build_segmenter
from online3d.models.point.minkunet import MinkUNetConfig
from online3d.perceiver import OnlinePerceiver

W = 8
POINT = MinkUNetConfig(
    in_channels=3, stem_channels=W, encoder_channels=(W, 2 * W, 2 * W, 4 * W),
    encoder_blocks=(1, 1, 1, 1), decoder_channels=(2 * W, 2 * W, W, W),
    decoder_blocks=(1, 1, 1, 1), stem_kernel=3,
)  # fmt: skip
IMAGE = ImageNetConfig(depth=18, width=8, out_channels=16)
PRE = PreprocessConfig(num_points=3000)


def config(adapters: AdapterConfig | None) -> SegmenterConfig:
    return SegmenterConfig(num_classes=20, voxel_size=0.08, image=IMAGE, point=POINT,
                           adapters=adapters)  # fmt: skip


@pytest.fixture(scope="module")
def frames():
    scene = SynthScene.sample(7, 0, SynthConfig(frames=6, width=96, height=72, speed=(0.2, 0.3)))
    return list(scene.frames())


def randomise_adapters(model) -> None:
    """Give the zero-initialised adapter layers non-zero weights (a 'trained' adapter)."""
    g = torch.Generator().manual_seed(0)
    for name, p in model.adapters.named_parameters():
        if name.endswith(("merge_bn.weight", "bn2.weight", "r2.weight")):
            p.data = torch.randn(p.shape, generator=g) * 0.5


def test_zero_init_online_equals_sv_on_a_stream(frames):
    torch.manual_seed(0)
    sv = build_segmenter(config(None)).eval()
    online = build_segmenter(config(AdapterConfig())).eval()
    online.load_state_dict(sv.state_dict(), strict=False)
    state = online.new_state()
    with torch.no_grad():
        for f in frames:
            b = collate([preprocess_frame(f, PRE)])
            diff = (sv(b).logits - online(b, state).logits).abs().max().item()
            assert diff < 1e-5
    assert all(len(m) > 0 for m in state.point_memory.values())  # the memory did fill


def test_streaming_equals_clip_forward(frames):
    torch.manual_seed(1)
    model = build_segmenter(config(AdapterConfig()))
    randomise_adapters(model)
    model.eval()
    inputs = [preprocess_frame(f, PRE) for f in frames]
    with torch.no_grad():
        clip = model.forward_clip([collate([x]) for x in inputs])
    perceiver = OnlinePerceiver(model, PRE)
    outs = [perceiver.step(f) for f in frames]
    for c, o in zip(clip, outs, strict=True):
        assert np.allclose(c.logits.softmax(1).numpy(), o.frame_scores, atol=1e-5)
    # the memory matters once adapters are trained: a fresh stream at frame 3 differs
    fresh = OnlinePerceiver(model, PRE)
    assert not np.allclose(fresh.step(frames[3]).frame_scores, outs[3].frame_scores, atol=1e-4)


def test_memory_stays_bounded(frames):
    cap = 150
    model = build_segmenter(config(AdapterConfig(max_voxels=cap, queue_length=2))).eval()
    state = model.new_state()
    sizes = []
    with torch.no_grad():
        for f in frames * 3:
            model(collate([preprocess_frame(f, PRE)]), state)
            sizes.append(max(len(m) for m in state.point_memory.values()))
    assert max(sizes) <= cap and sizes[-1] == cap


def test_bad_frames_are_skipped_without_side_effects(frames):
    torch.manual_seed(2)
    model = build_segmenter(config(AdapterConfig()))
    randomise_adapters(model)
    clean = OnlinePerceiver(model, PRE)
    for f in frames:
        ref = clean.step(f)
    noisy = OnlinePerceiver(model, PRE)
    bad_pose = dict(rgb=frames[0].rgb, depth=frames[0].depth, K=frames[0].K,
                    T_wc=np.full((4, 4), np.nan), index=99)  # fmt: skip
    empty = frames[1].with_(depth=np.zeros_like(frames[1].depth), index=98)
    with pytest.warns(UserWarning, match="skipped frame"):
        for i, f in enumerate(frames):
            noisy.step(f)
            if i == 2:
                s1 = noisy.step(bad_pose)
                s2 = noisy.step(empty)
    assert s1.skipped and "T_wc" in s1.reason and s1.frame_index == 99
    assert s2.skipped and "depth" in s2.reason
    final = noisy.scene()
    assert noisy.steps == clean.steps == len(frames)
    assert np.array_equal(final.labels, ref.labels) and np.allclose(final.scores, ref.scores)


def test_pause_and_resume_matches_uninterrupted(frames):
    torch.manual_seed(3)
    model = build_segmenter(config(AdapterConfig()))
    randomise_adapters(model)
    full = OnlinePerceiver(model, PRE)
    for f in frames:
        ref = full.step(f)
    first = OnlinePerceiver(model, PRE)
    for f in frames[:3]:
        first.step(f)
    saved = first.state_dict()
    second = OnlinePerceiver(model, PRE)
    second.load_state_dict(saved)
    for f in frames[3:]:
        out = second.step(f)
    assert np.allclose(out.scores, ref.scores, atol=1e-6)
    assert np.array_equal(out.labels, ref.labels)
