"""The paper's module ablations as adapter switches (Tables 4-5): point memory merge rule,
query box scale s, image adapter temporal shift; defaults keep the paper's behaviour."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from online3d.config import AdapterConfig, ConfigError, ExperimentConfig, from_dict
from online3d.factory.models import build_adapters
from online3d.models.adapters.image_adapter import ImageMemoryAdapter
from online3d.models.adapters.memory import PointMemory
from online3d.models.adapters.point_adapter import PointMemoryAdapter
from online3d.sparse import make_sparse, world_coords

CONFIGS = Path(__file__).resolve().parents[2] / "configs"


def two_frames(mem: PointMemory) -> None:
    """Voxel (0,1,1,1) in both frames, (0,2,2,2) only in the first, (0,3,3,3) only in the second."""
    mem.merge(torch.tensor([[0, 1, 1, 1], [0, 2, 2, 2]]), torch.tensor([[1.0, 5.0], [7.0, 8.0]]), 0)
    mem.merge(torch.tensor([[0, 1, 1, 1], [0, 3, 3, 3]]), torch.tensor([[4.0, 2.0], [6.0, 0.0]]), 1)


def by_voxel(mem: PointMemory) -> dict:
    return {
        tuple(c): (f.tolist(), int(t))
        for c, f, t in zip(mem.coords.tolist(), mem.features, mem.timestamps, strict=True)
    }


def test_max_merge_keeps_channelwise_max():
    mem = PointMemory(2, max_voxels=100)
    assert mem.merge_rule == "max"  # the default
    two_frames(mem)
    assert by_voxel(mem) == {
        (0, 1, 1, 1): ([4.0, 5.0], 1),
        (0, 2, 2, 2): ([7.0, 8.0], 0),
        (0, 3, 3, 3): ([6.0, 0.0], 1),
    }


def test_replace_merge_keeps_newest_feature():
    mem = PointMemory(2, max_voxels=100, merge_rule="replace")
    two_frames(mem)
    assert by_voxel(mem) == {
        (0, 1, 1, 1): ([4.0, 2.0], 1),
        (0, 2, 2, 2): ([7.0, 8.0], 0),
        (0, 3, 3, 3): ([6.0, 0.0], 1),
    }
    # the frame's feature keeps its gradient, the replaced one gets none
    mem = PointMemory(2, max_voxels=100, merge_rule="replace")
    a = torch.tensor([[9.0, 9.0]], requires_grad=True)
    b = torch.tensor([[0.0, 1.0]], requires_grad=True)
    c = torch.tensor([[0, 0, 0, 0]])
    mem.merge(c, a, 0)
    mem.merge(c, b, 1)
    mem.features.sum().backward()
    assert a.grad.tolist() == [[0.0, 0.0]] and b.grad.tolist() == [[1.0, 1.0]]


def test_adapter_memories_follow_the_merge_switch():
    assert PointMemoryAdapter(4).new_memory().merge_rule == "max"
    assert PointMemoryAdapter(4, memory_merge="replace").new_memory().merge_rule == "replace"
    ad = build_adapters(AdapterConfig(memory_merge="replace", image=False), (4, 4, 4, 4), None)
    assert {m.merge_rule for m in ad.new_state().point_memory.values()} == {"replace"}
    ad = build_adapters(AdapterConfig(image=False), (4, 4, 4, 4), None)
    assert {m.merge_rule for m in ad.new_state().point_memory.values()} == {"max"}


def test_invalid_merge_and_scale_are_refused():
    with pytest.raises(ConfigError, match=r"memory_merge must be one of \['max', 'replace'\]"):
        AdapterConfig(memory_merge="mean")
    with pytest.raises(ValueError, match="merge_rule must be one of"):
        PointMemory(2, max_voxels=10, merge_rule="mean")
    with pytest.raises(ValueError, match="memory_merge must be one of"):
        PointMemoryAdapter(4, memory_merge="min")
    with pytest.raises(ConfigError, match=r"scale \(s\) must be >= 1"):
        AdapterConfig(scale=0.5)
    with pytest.raises(ValueError, match="scale s must be >= 1"):
        PointMemoryAdapter(4, scale=0.9)
    assert AdapterConfig(scale=1.0).scale == 1.0
    # from a JSON config: the error names the field and the file
    data = to_json_dict("semseg_synth_online_adapters.json")
    data["model"]["adapters"]["memory_merge"] = "avg"
    with pytest.raises(ConfigError, match="AdapterConfig.memory_merge"):
        from_dict(ExperimentConfig, data)


def test_scale_one_queries_only_the_frame_box():
    mem = PointMemory(1, max_voxels=1000)
    # a row of memory voxels along x, from -6 to 9
    xs = torch.arange(-6, 10)
    row = torch.stack([torch.zeros_like(xs), xs, torch.zeros_like(xs), torch.zeros_like(xs)], 1)
    mem.merge(row, torch.zeros(len(xs), 1), 0)
    frame = torch.tensor([[0, 0, 0, 0], [0, 3, 0, 0]])  # box x in [0, 4), y, z in [0, 1)
    inside = lambda s: sorted(mem.coords[mem.neighbours(frame, s), 1].tolist())  # noqa: E731
    assert inside(1.0) == [0, 1, 2, 3]
    # s = 2.5: x extent 4 -> 10 about the centre 2: [-3, 7); y, z extent 1 -> 2.5 (still 0)
    assert inside(2.5) == list(range(-3, 7))


def adapter_output(scale: float, outside_feature: float) -> torch.Tensor:
    """A trained-looking adapter on a 3x3x1 frame; memory holds one voxel just outside the
    frame's box (x = max + 1), inside the s = 2.5 box."""
    torch.manual_seed(0)
    ad = PointMemoryAdapter(4, scale=scale, max_voxels=1000).eval()
    torch.nn.init.ones_(ad.block.merge_bn.weight)
    g = torch.Generator().manual_seed(1)
    grid = torch.tensor([[i, j, 0] for i in range(3) for j in range(3)])
    x, origin = make_sparse(torch.randn(len(grid), 4, generator=g), grid)
    own = world_coords(x, origin, 1)
    mem = ad.new_memory()
    far = own[:1].clone()
    far[0, 0] = own[:, 0].max() + 1
    mem.merge(torch.cat([torch.zeros((1, 1), dtype=torch.int64), far], 1),
              torch.full((1, 4), outside_feature), 0)  # fmt: skip
    with torch.no_grad():
        return ad(x, origin, 1, mem, 1).features


def test_point_adapter_scale_one_ignores_memory_outside_the_box():
    assert torch.equal(adapter_output(1.0, 0.0), adapter_output(1.0, 50.0))
    assert not torch.allclose(adapter_output(2.5, 0.0), adapter_output(2.5, 50.0))


def run_two_steps(ad: ImageMemoryAdapter, prev: torch.Tensor, cur: torch.Tensor) -> torch.Tensor:
    _, cache = ad(prev, None)
    out, _ = ad(cur, cache)
    return out


def image_adapter(shift: bool) -> ImageMemoryAdapter:
    torch.manual_seed(0)
    ad = ImageMemoryAdapter(16, tau=8, temporal_shift=shift).eval()
    torch.nn.init.normal_(ad.r2.weight)  # non-zero R2, so the output sees the block
    return ad


def test_no_shift_output_does_not_depend_on_previous_frame():
    g = torch.Generator().manual_seed(1)
    prev_a, prev_b, cur = (torch.randn(1, 16, 4, 5, generator=g) for _ in range(3))
    with torch.no_grad():
        ad = image_adapter(shift=False)
        a, b = run_two_steps(ad, prev_a, cur), run_two_steps(ad, prev_b, cur)
        assert torch.equal(a, b)
        # ...and equals a first frame with no cache at all; the block sees R1(cur) unshifted
        alone, cache = ad(cur, None)
        assert torch.equal(a, alone)
        assert torch.allclose(cache, ad.r1(cur)[:, : ad.shift])
        ad_shift = image_adapter(shift=True)
        a, b = run_two_steps(ad_shift, prev_a, cur), run_two_steps(ad_shift, prev_b, cur)
        assert not torch.allclose(a, b)


def test_builder_threads_image_shift():
    ad = build_adapters(AdapterConfig(point=False, to2d=False), (4,), [8, 8, 8, 16, 16])
    assert all(a.temporal_shift for a in ad.image.values())
    ad = build_adapters(
        AdapterConfig(point=False, to2d=False, image_shift=False), (4,), [8, 8, 8, 16, 16]
    )
    assert sorted(int(k) for k in ad.image) == [3, 4]
    assert not any(a.temporal_shift for a in ad.image.values())


def to_json_dict(name: str) -> dict:
    return json.loads((CONFIGS / name).read_text())


def test_config_without_new_keys_loads_with_defaults():
    data = to_json_dict("semseg_synth_online_adapters.json")
    assert "memory_merge" not in data["model"]["adapters"]
    assert "image_shift" not in data["model"]["adapters"]
    cfg = from_dict(ExperimentConfig, data)
    assert cfg.model.adapters.memory_merge == "max"
    assert cfg.model.adapters.image_shift is True
    assert cfg.model.adapters.scale == 2.5


@pytest.mark.parametrize(
    ("stem", "field", "value"),
    [
        ("replace", "memory_merge", "replace"),
        ("s1", "scale", 1.0),
        ("noshift", "image_shift", False),
    ],
)
def test_ablation_configs_change_only_their_switch(stem, field, value):
    base = to_json_dict("semseg_synth_online_adapters.json")
    other = to_json_dict(f"semseg_synth_online_{stem}.json")
    assert other["name"] == f"semseg_synth_online_{stem}"
    assert other["model"]["adapters"][field] == value
    for d in (base, other):
        d.pop("name")
        d["model"]["adapters"].pop(field, None)
    assert other == base
    cfg = from_dict(ExperimentConfig, to_json_dict(f"semseg_synth_online_{stem}.json"))
    assert getattr(cfg.model.adapters, field) == value
