"""FCAF3D-SV detector: backbone levels, head pruning, training, zero-init adapters, streaming."""

from __future__ import annotations

import copy
import time

import pytest
import torch

from online3d.config import (
    DetectorConfig,
    detector_adapter_config,
    detector_small_config,
    from_dict,
    replace,
    to_dict,
)
from online3d.data.preprocess import Batch
from online3d.factory.models import build_detector
from online3d.geometry.boxes import box_iou_3d
from online3d.geometry.voxel import voxelize_points
from online3d.models.perception.detector import Detector
from online3d.models.point.sparse_resnet import SparseResNet, sparse_resnet_small_config
from online3d.sparse import make_sparse, world_coords

H, W = 48, 64


def _scene(seed: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """3 boxes standing on z = 0 in front of the camera: boxes (3, 6), classes, colours."""
    g = torch.Generator().manual_seed(seed)
    boxes = []
    for i, x in enumerate((-1.0, 0.2, 1.2)):
        size = 0.5 + 0.7 * torch.rand(3, generator=g)
        c = torch.tensor([x + 0.2 * (float(torch.rand(1, generator=g)) - 0.5), 0.3 * i, 0.0])
        lo = c - torch.cat([size[:2] / 2, torch.zeros(1)])
        boxes.append(torch.cat([lo, lo + size]))
    classes = torch.randint(0, 18, (3,), generator=g)
    return torch.stack(boxes), classes, torch.rand(3, 3, generator=g)


def _frame(scene: tuple, seed: int, n: int, cam_x: float = 0.0) -> dict:
    """Points on the box surfaces, a splatted image, and a camera looking along +y."""
    boxes, _, colours = scene
    g = torch.Generator().manual_seed(seed)
    per = n // len(boxes)
    pts, cols = [], []
    for i, box in enumerate(boxes):
        lo, size = box[:3], box[3:] - box[:3]
        areas = torch.stack([size[1] * size[2], size[0] * size[2], size[0] * size[1]]).repeat(2)
        face = torch.multinomial(areas, per, replacement=True, generator=g)
        p = lo + torch.rand(per, 3, generator=g) * size
        axis = face % 3
        p[torch.arange(per), axis] = lo[axis] + (face // 3).float() * size[axis]
        pts.append(p)
        cols.append((colours[i] + 0.1 * torch.randn(per, 3, generator=g)).clamp(0, 1))
    pts, cols = torch.cat(pts), torch.cat(cols)
    K = torch.tensor([[40.0, 0, W / 2], [0, 40.0, H / 2], [0, 0, 1]])
    T = torch.eye(4)
    T[:3, :3] = torch.tensor([[1.0, 0, 0], [0, 0, 1], [0, -1, 0]])  # x right, y down = -z
    T[:3, 3] = torch.tensor([cam_x, -3.5, 0.6])
    cam = (pts - T[:3, 3]) @ T[:3, :3]
    u = (K[0, 0] * cam[:, 0] / cam[:, 2] + K[0, 2]).round().long().clamp(0, W - 1)
    v = (K[1, 1] * cam[:, 1] / cam[:, 2] + K[1, 2]).round().long().clamp(0, H - 1)
    img = torch.full((H, W, 3), 128, dtype=torch.uint8)
    img[v, u] = (cols * 255).to(torch.uint8)
    return {"points": pts, "colors": cols, "image": img, "K": K, "T": T}


def _batch(frames: list[dict]) -> Batch:
    ids = [torch.full((len(f["points"]),), i, dtype=torch.int64) for i, f in enumerate(frames)]
    return Batch(
        torch.cat([f["points"] for f in frames]), torch.cat([f["colors"] for f in frames]),
        torch.cat(ids), torch.stack([f["image"] for f in frames]),
        torch.stack([f["K"] for f in frames]), torch.stack([f["T"] for f in frames]),
        None, None, len(frames),
    )  # fmt: skip


def _stream(n_steps: int = 3, n: int = 1200) -> list[Batch]:
    scenes = [_scene(10), _scene(11)]
    return [
        _batch([_frame(s, 100 * t + j, n, cam_x=0.2 * t) for j, s in enumerate(scenes)])
        for t in range(n_steps)
    ]


def _max_diff(a: list, b: list) -> float:
    diffs = []
    for pa, pb in zip(a, b, strict=True):
        assert torch.equal(pa.coords, pb.coords)
        for name in ("cls_logits", "centerness", "distances"):
            diffs.append(float((getattr(pa, name) - getattr(pb, name)).abs().max()))
    return max(diffs)


def test_backbone_levels_are_the_strided_voxel_sets() -> None:
    torch.manual_seed(0)
    net = SparseResNet(sparse_resnet_small_config(3, 8))
    vox = torch.unique(torch.randint(-40, 40, (800, 3)), dim=0)
    b = torch.randint(0, 2, (len(vox),))
    x, origin = make_sparse(torch.rand(len(vox), 3), vox, batch=b, batch_size=2)
    levels = net(x)
    assert net.strides == (2, 4, 8, 16) and net.out_channels == (8, 16, 32, 64)
    for lvl, s, ch in zip(levels, net.strides, net.out_channels, strict=True):
        cells = torch.cat([b[:, None], torch.div(vox, s, rounding_mode="floor")], 1)
        expected = torch.unique(cells, dim=0)
        got = torch.cat([lvl.indices[:, :1].long(), world_coords(lvl, origin, s)], 1)
        assert torch.equal(torch.unique(got, dim=0), expected)
        assert lvl.features.shape == (len(expected), ch)


def test_pruning_keeps_at_most_k_sites_and_only_their_children() -> None:
    torch.manual_seed(0)
    cfg = detector_small_config(width=8, prune_k=6)
    model = build_detector(replace(cfg, image=None)).eval()
    batch = _stream(1, 1500)[0]
    vox, pooled, _ = voxelize_points(batch.points, 0.04, batch.colors - 0.5, batch=batch.batch)
    x, origin = make_sparse(pooled, vox[:, 1:], batch=vox[:, 0].long(), batch_size=2)
    with torch.no_grad():
        levels = model.backbone(x)
        preds = model.head(levels, origin, 0.04)
    assert [len(p.batch) for p in preds][-1] == len(levels[-1].indices)
    for i in range(3, 0, -1):
        kept = preds[i].kept
        assert kept is not None
        counts = torch.bincount(preds[i].batch[kept], minlength=2)
        smallest = int(torch.bincount(preds[i].batch).min())
        assert counts.max() <= 6 and counts.min() == min(6, smallest)
        # the kept voxels have the highest max class logit of their batch item
        for b in range(2):
            rows = torch.nonzero(preds[i].batch == b).squeeze(1)
            best = preds[i].cls_logits[rows].max(1).values.topk(min(6, len(rows))).values
            got = preds[i].cls_logits[kept[preds[i].batch[kept] == b]].max(1).values
            assert torch.allclose(got.sort().values, best.sort().values)
        # level i-1 = exactly the backbone voxels whose parent was kept
        parents = torch.cat([preds[i].batch[kept, None], preds[i].coords[kept]], 1)
        bb = torch.cat([levels[i - 1].indices[:, :1].long(),
                        world_coords(levels[i - 1], origin, 2 ** i)], 1)  # fmt: skip
        bb_parent = torch.cat([bb[:, :1], torch.div(bb[:, 1:], 2, rounding_mode="floor")], 1)
        has_parent = (bb_parent[:, None, :] == parents[None]).all(-1).any(1)
        got = torch.cat([preds[i - 1].batch[:, None], preds[i - 1].coords], 1)
        assert torch.equal(torch.unique(got, dim=0), torch.unique(bb[has_parent], dim=0))
        assert len(got) <= 8 * 6 * 2


def test_head_decodes_known_regression_at_voxel_centres() -> None:
    cfg = detector_small_config(width=8)
    model = build_detector(replace(cfg, image=None)).eval()
    with torch.no_grad():
        model.head.reg.weight.zero_()
        model.head.reg.bias.copy_(torch.log(torch.tensor([1.0, 2.0, 3.0, 1.0, 1.0, 0.5])))
    p = torch.tensor([[0.41, -0.13, 0.22]])  # base voxel (10, -4, 5) at 4 cm
    batch = Batch(p, torch.rand(1, 3), torch.zeros(1, dtype=torch.long),
                  torch.zeros(1, H, W, 3, dtype=torch.uint8), torch.eye(3)[None],
                  torch.eye(4)[None], None, None, 1)  # fmt: skip
    with torch.no_grad():
        out = model(batch)
    for lvl, s in zip(out.levels, (2, 4, 8, 16), strict=True):
        edge = 0.04 * s
        coord = torch.div(torch.tensor([10, -4, 5]), s, rounding_mode="floor")
        centre = (coord.float() + 0.5) * edge
        assert torch.equal(lvl.coords[0], coord)
        d = edge * torch.tensor([1.0, 2.0, 3.0, 1.0, 1.0, 0.5])
        assert torch.allclose(lvl.boxes[0], torch.cat([centre - d[:3], centre + d[3:]]), atol=1e-6)


def test_tiny_training_run_learns_the_boxes() -> None:
    torch.manual_seed(0)
    scenes = [_scene(1), _scene(2)]
    batch = _batch([_frame(s, 5 + i, 1000) for i, s in enumerate(scenes)])
    gt_boxes = [s[0] for s in scenes]
    gt_classes = [s[1] for s in scenes]
    model = build_detector(detector_small_config())
    opt = torch.optim.AdamW(model.parameters(), lr=3e-3)
    start = time.perf_counter()
    losses = []
    for _ in range(35):
        loss = model.loss(model(batch), gt_boxes, gt_classes)
        opt.zero_grad()
        loss["total"].backward()
        opt.step()
        losses.append(loss["total"].item())
    elapsed = time.perf_counter() - start
    assert losses[-1] < 0.7 * losses[0], losses
    assert elapsed < 60
    model.eval()
    with torch.no_grad():
        preds = model.predict(model(batch))
    hits = 0
    for (boxes, _, classes), gb, gc in zip(preds, gt_boxes, gt_classes, strict=True):
        iou = box_iou_3d(gb, boxes) * (gc[:, None] == classes[None, :])
        hits += int((iou.max(1).values > 0.25).sum()) if len(boxes) else 0
    assert hits >= 5, f"only {hits} of 6 GT boxes found"


@pytest.fixture(scope="module")
def sv_and_online() -> tuple[Detector, Detector]:
    torch.manual_seed(0)
    sv = build_detector(detector_small_config(width=8)).eval()
    online = build_detector(detector_small_config(width=8, adapters=detector_adapter_config()))
    missing, unexpected = online.load_state_dict(sv.state_dict(), strict=False)
    assert not unexpected
    assert missing and all(k.startswith("adapters.") for k in missing)
    assert {k.split(".")[1] for k in missing} == {"point", "image", "to2d"}
    return sv, online.eval()


def test_untrained_adapters_leave_outputs_unchanged(sv_and_online) -> None:  # noqa: ANN001
    sv, online = sv_and_online
    stream = _stream(3)
    state = online.new_state()
    with torch.no_grad():
        for t, b in enumerate(stream):
            out_on = online(b, state)
            out_sv = sv(b)
            assert _max_diff(out_on.levels, out_sv.levels) < 1e-5
            assert state.t == t + 1
    assert all(len(m) > 0 for m in state.point_memory.values())


def test_streaming_equals_clip(sv_and_online) -> None:  # noqa: ANN001
    online = copy.deepcopy(sv_and_online[1])
    # give the adapters non-zero outputs so that the memory matters
    with torch.no_grad():
        for name, p in online.adapters.named_parameters():
            if "merge_bn" in name or "r2" in name or "bn2" in name:
                p.normal_(0, 0.1)
    stream = _stream(3)
    with torch.no_grad():
        clip = online.forward_clip(stream)
        state = online.new_state()
        steps = [online(b, state) for b in stream]
        fresh = online(stream[2], online.new_state())
    for a, b in zip(clip, steps, strict=True):
        assert _max_diff(a.levels, b.levels) < 1e-6
    assert _max_diff(clip[2].levels, fresh.levels) > 1e-4  # the memory changes step 3


def test_inference_reads_the_point_adapters_at_the_frame_voxels_only(sv_and_online) -> None:  # noqa: ANN001
    """In inference the point adapters compute their block at the frame's voxels only (the
    cost follows the frame, not the memory): the same outputs as the block over every
    neighbour voxel (within 1e-5) and the same memory contents, step after step."""
    from online3d.models.adapters.point_adapter import PointMemoryAdapter

    online = copy.deepcopy(sv_and_online[1])
    with torch.no_grad():
        for p in online.adapters.parameters():
            p.normal_(0, 0.2)
    adapters = [m for m in online.modules() if isinstance(m, PointMemoryAdapter)]
    assert adapters
    stream = _stream(4)
    runs = []
    for fast in (True, False):
        for m in adapters:
            m.read_at_frame = fast
            m.block.bf16_gemm = False  # float32: the 1e-5 comparison
        state = online.new_state()
        with torch.no_grad():
            runs.append(([online(b, state) for b in stream], state))
    (fast_out, fast_state), (full_out, full_state) = runs
    for a, b in zip(fast_out, full_out, strict=True):
        assert _max_diff(a.levels, b.levels) < 1e-5
    for k, mem in fast_state.point_memory.items():
        other = full_state.point_memory[k]
        assert torch.equal(mem.coords, other.coords)
        assert torch.allclose(mem.features, other.features, atol=1e-5)


def test_bf16_point_adapters_stay_close_on_a_stream(sv_and_online) -> None:  # noqa: ANN001
    """The point adapters' bfloat16 GEMMs (the default where the CPU has them) move the
    levels by a small fraction of the adapters' own contribution, step after step, and
    leave the memory's voxels as they are."""
    from online3d.models.adapters.point_adapter import PointMemoryAdapter
    from online3d.sparse.gather import cpu_bf16_matmul

    if not cpu_bf16_matmul():
        pytest.skip("this CPU has no native bfloat16 GEMM")
    sv = sv_and_online[0]
    online = copy.deepcopy(sv_and_online[1])
    with torch.no_grad():
        for p in online.adapters.parameters():
            p.normal_(0, 0.2)
    adapters = [m for m in online.modules() if isinstance(m, PointMemoryAdapter)]
    stream = _stream(4)
    runs = []
    for low in (True, False):
        for m in adapters:
            m.block.bf16_gemm = low
        state = online.new_state()
        with torch.no_grad():
            runs.append(([online(b, state) for b in stream], state))
    with torch.no_grad():
        plain = [sv(b) for b in stream]
    (low_out, low_state), (exact_out, exact_state) = runs
    for a, b, c in zip(low_out, exact_out, plain, strict=True):
        effect = _max_diff(b.levels, c.levels)  # what the adapters add
        assert effect > 1e-3
        assert _max_diff(a.levels, b.levels) < 0.05 * effect
    for k, mem in low_state.point_memory.items():
        assert torch.equal(mem.coords, exact_state.point_memory[k].coords)


def test_config_round_trips_through_json_dicts() -> None:
    cfg = detector_small_config(adapters=detector_adapter_config(queue_length=20))
    assert from_dict(DetectorConfig, to_dict(cfg)) == cfg
    assert from_dict(DetectorConfig, {}) == DetectorConfig()
