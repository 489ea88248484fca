"""Detection AP (VoteNet / ScanNet protocol) on hand-computed cases and a brute-force check."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from online3d.eval.detection import DetectionEvaluator, average_precision

UNIT = [0.0, 0.0, 0.0, 1.0, 1.0, 1.0]
FAR = [5.0, 5.0, 0.0, 6.0, 6.0, 1.0]


def shifted(d: float) -> list[float]:
    """UNIT moved by d along x: IoU with UNIT = (1 - d) / (1 + d)."""
    return [d, 0.0, 0.0, 1.0 + d, 1.0, 1.0]


def add(ev, pred, scores, pcls, gt, gcls):
    ev.add_scene(
        np.array(pred, dtype=np.float64).reshape(-1, 6),
        np.array(scores, dtype=np.float64),
        np.array(pcls, dtype=np.int64),
        np.array(gt, dtype=np.float64).reshape(-1, 6),
        np.array(gcls, dtype=np.int64),
    )


def test_average_precision_by_hand():
    # recall 0.5 at precision 1, then recall 1 at precision 2/3 (after a dip to 0.5):
    # 0.5 * 1 + 0.5 * 2/3.
    ap = average_precision(np.array([0.5, 0.5, 1.0]), np.array([1.0, 0.5, 2 / 3]))
    assert ap == pytest.approx(5 / 6)
    assert average_precision(np.array([0.25]), np.array([1.0])) == pytest.approx(0.25)


def test_perfect_detections_give_ap_one():
    ev = DetectionEvaluator(3)
    add(ev, [UNIT, FAR], [0.9, 0.3], [0, 2], [FAR, UNIT], [2, 0])
    add(ev, [FAR], [0.5], [0], [FAR], [0])
    r = ev.compute()
    for key in ("0.25", "0.5"):
        assert r[f"AP@{key}"][0] == 1.0 and r[f"AP@{key}"][2] == 1.0
        assert math.isnan(r[f"AP@{key}"][1])  # no gt of class 1: excluded
        assert r[f"mAP@{key}"] == 1.0 and r[f"mAR@{key}"] == 1.0
    assert r["num_scenes"] == 2


def test_no_detections_give_ap_zero():
    ev = DetectionEvaluator(2)
    add(ev, [], [], [], [UNIT, FAR], [0, 1])
    r = ev.compute()
    assert r["AP@0.25"] == [0.0, 0.0] and r["mAP@0.5"] == 0.0 and r["AR@0.5"] == [0.0, 0.0]


def test_duplicate_detection_lowers_precision():
    # Two gt boxes; ranked detections: TP on A (0.9), duplicate of A (0.8, FP), TP on B (0.7).
    # tp = 1, 0, 1 -> recall 0.5, 0.5, 1; precision 1, 0.5, 2/3 -> AP = 0.5*1 + 0.5*2/3.
    ev = DetectionEvaluator(1)
    add(ev, [UNIT, shifted(0.05), FAR], [0.9, 0.8, 0.7], [0, 0, 0], [UNIT, FAR], [0, 0])
    r = ev.compute()
    assert r["AP@0.25"][0] == pytest.approx(5 / 6) and r["AP@0.5"][0] == pytest.approx(5 / 6)
    # The same duplicate ranked last costs nothing: 0.5*1 + 0.5*1.
    ev2 = DetectionEvaluator(1)
    add(ev2, [UNIT, FAR, shifted(0.05)], [0.9, 0.8, 0.7], [0, 0, 0], [UNIT, FAR], [0, 0])
    assert ev2.compute()["AP@0.5"][0] == pytest.approx(1.0)


def test_false_positive_ranked_first():
    # FP (0.9) then TP (0.8) on one gt: precision 0, 1/2 at recall 0, 1 -> AP 0.5.
    ev = DetectionEvaluator(1)
    add(ev, [FAR, UNIT], [0.9, 0.8], [0, 0], [UNIT], [0])
    assert ev.compute()["AP@0.5"][0] == pytest.approx(0.5)


def test_unmatched_gt_lowers_recall():
    # Three gt boxes, one found: recall 1/3 at precision 1 -> AP 1/3, AR 1/3.
    ev = DetectionEvaluator(1)
    add(ev, [UNIT], [0.6], [0], [UNIT, FAR, [10, 10, 0, 11, 11, 1]], [0, 0, 0])
    r = ev.compute()
    assert r["AP@0.25"][0] == pytest.approx(1 / 3) and r["AR@0.25"][0] == pytest.approx(1 / 3)


def test_iou_just_below_and_above_threshold():
    above, below = shifted(0.33), shifted(0.34)  # IoU 0.5038 and 0.4925
    ev = DetectionEvaluator(1, iou_thresholds=(0.25, 0.5))
    add(ev, [above], [0.9], [0], [UNIT], [0])
    r = ev.compute()
    assert r["AP@0.5"][0] == 1.0 and r["AP@0.25"][0] == 1.0
    ev = DetectionEvaluator(1, iou_thresholds=(0.25, 0.5))
    add(ev, [below], [0.9], [0], [UNIT], [0])
    r = ev.compute()
    assert r["AP@0.5"][0] == 0.0 and r["AP@0.25"][0] == 1.0
    # IoU exactly at the threshold counts (>=): shift 1/3 in binary-exact form, IoU 0.5.
    ev = DetectionEvaluator(1, iou_thresholds=(0.5,))
    add(ev, [[0.0, 0, 0, 4, 1, 1]], [0.9], [0], [[2.0, 0, 0, 6, 1, 1]], [0])
    assert ev.compute()["AP@0.5"][0] == 0.0  # IoU 2/6 < 0.5
    ev = DetectionEvaluator(1, iou_thresholds=(1 / 3,))
    add(ev, [[0.0, 0, 0, 4, 1, 1]], [0.9], [0], [[2.0, 0, 0, 6, 1, 1]], [0])
    assert ev.compute()[f"AP@{1 / 3:g}"][0] == 1.0


def test_best_gt_already_matched_is_a_false_positive():
    # gt A = UNIT, gt B = shifted(0.2). Detection 1 (0.9) takes A. Detection 2 (0.8) has IoU
    # 0.905 with A and 0.739 with B: its best gt is A, already matched -> FP (VoteNet),
    # although B would have matched. tp = 1, 0 -> AP 0.5.
    ev = DetectionEvaluator(1)
    add(ev, [UNIT, shifted(0.05)], [0.9, 0.8], [0, 0], [UNIT, shifted(0.2)], [0, 0])
    assert ev.compute()["AP@0.5"][0] == pytest.approx(0.5)


def test_two_scenes_never_match_across():
    # Scene 0 predicts where scene 1 has its gt, and vice versa: nothing matches.
    ev = DetectionEvaluator(1)
    add(ev, [FAR], [0.9], [0], [UNIT], [0])
    add(ev, [UNIT], [0.8], [0], [FAR], [0])
    assert ev.compute()["AP@0.25"][0] == 0.0
    # Same boxes in a single scene: both match.
    ev = DetectionEvaluator(1)
    add(ev, [FAR, UNIT], [0.9, 0.8], [0, 0], [UNIT, FAR], [0, 0])
    assert ev.compute()["AP@0.25"][0] == 1.0


def test_classes_never_match_across():
    ev = DetectionEvaluator(2)
    add(ev, [UNIT], [0.9], [1], [UNIT], [0])
    r = ev.compute()
    assert r["AP@0.5"][0] == 0.0 and math.isnan(r["AP@0.5"][1])
    assert r["mAP@0.5"] == 0.0  # class 1 has no gt: not in the mean


def test_scores_rank_across_scenes():
    # One gt per scene; scene 1's FP outranks scene 0's TP: tp = 0, 1, 1 over 2 gt ->
    # precision 0, 1/2, 2/3 at recall 0, 1/2, 1 -> AP = 0.5 * 2/3 + 0.5 * 2/3 = 2/3.
    ev = DetectionEvaluator(1)
    add(ev, [UNIT], [0.5], [0], [UNIT], [0])
    add(ev, [UNIT, FAR], [0.9, 0.4], [0, 0], [FAR], [0])
    assert ev.compute()["AP@0.5"][0] == pytest.approx(2 / 3)


def brute_force_ap(scenes, c, thr):
    """Independent reference: rank all class-c detections, match greedily with Python IoU;
    AP = sum over true positives of (1 / npos) * (max precision at this rank or later)."""

    def iou(a, b):
        inter = 1.0
        for k in range(3):
            inter *= max(0.0, min(a[k + 3], b[k + 3]) - max(a[k], b[k]))
        va = np.prod([a[k + 3] - a[k] for k in range(3)])
        vb = np.prod([b[k + 3] - b[k] for k in range(3)])
        return inter / (va + vb - inter)

    npos = sum(int((np.array(s[4]) == c).sum()) for s in scenes)
    if npos == 0:
        return float("nan")
    dets = [
        (-s[1][k], si, k) for si, s in enumerate(scenes) for k in range(len(s[1])) if s[2][k] == c
    ]
    dets.sort()
    used = [set() for _ in scenes]
    hits = []
    for _, si, k in dets:
        pb, _, _, gb, gc = scenes[si]
        cands = [(iou(pb[k], gb[j]), -j) for j in range(len(gb)) if gc[j] == c]
        hit = False
        if cands:
            best_iou, neg_j = max(cands)
            if best_iou >= thr and -neg_j not in used[si]:
                used[si].add(-neg_j)
                hit = True
        hits.append(hit)
    precision = [sum(hits[: i + 1]) / (i + 1) for i in range(len(hits))]
    return sum(max(precision[i:]) / npos for i in range(len(hits)) if hits[i])


def test_random_scenes_match_brute_force():
    rng = np.random.default_rng(0)
    scenes = []
    ev = DetectionEvaluator(3, iou_thresholds=(0.25, 0.5))
    for _ in range(6):
        m = int(rng.integers(0, 6))
        gc = rng.integers(0, 3, size=m)
        lo = rng.uniform(0, 3, size=(m, 3))
        gb = np.concatenate([lo, lo + rng.uniform(0.3, 1.0, size=(m, 3))], axis=1)
        # Noisy copies of gt (some duplicated) plus random clutter.
        src = rng.integers(0, max(m, 1), size=2 * m) if m else np.zeros(0, dtype=int)
        sigma = rng.uniform(0.01, 0.2, size=(len(src), 1))  # IoUs on both sides of 0.5
        noisy = gb[src] + sigma * rng.normal(size=(len(src), 6)) if m else np.zeros((0, 6))
        lo2 = rng.uniform(0, 3, size=(3, 3))
        clutter = np.concatenate([lo2, lo2 + rng.uniform(0.3, 1.0, size=(3, 3))], axis=1)
        pb = np.concatenate([noisy, clutter])
        pb = np.concatenate([np.minimum(pb[:, :3], pb[:, 3:]), np.maximum(pb[:, :3], pb[:, 3:])], 1)
        pc = np.concatenate([gc[src] if m else np.zeros(0, dtype=int), rng.integers(0, 3, 3)])
        ps = rng.uniform(0, 1, size=len(pb))
        ev.add_scene(torch.from_numpy(pb), torch.from_numpy(ps), torch.from_numpy(pc), gb, gc)
        scenes.append((pb.tolist(), ps.tolist(), pc.tolist(), gb.tolist(), gc.tolist()))
    r = ev.compute()
    for thr, key in ((0.25, "0.25"), (0.5, "0.5")):
        for c in range(3):
            ref = brute_force_ap(scenes, c, thr)
            got = r[f"AP@{key}"][c]
            assert (math.isnan(ref) and math.isnan(got)) or got == pytest.approx(ref)


def test_format_table_and_errors():
    ev = DetectionEvaluator(2)
    add(ev, [UNIT], [0.9], [0], [UNIT], [0])
    lines = ev.format_table(["chair", "table"]).splitlines()
    assert lines[0].split() == ["class", "AP@0.25", "AP@0.5"]
    assert lines[2].split() == ["chair", "100.00", "100.00"]
    assert lines[3].split() == ["table", "-", "-"]
    assert lines[-2].split() == ["mAP", "100.00", "100.00"]
    with pytest.raises(ValueError, match="pred_classes"):
        add(ev, [UNIT], [0.9], [5], [UNIT], [0])
    with pytest.raises(ValueError, match="one each"):
        add(ev, [UNIT], [0.9, 0.1], [0], [UNIT], [0])
    with pytest.raises(ValueError, match="class names"):
        ev.format_table(["a"])
