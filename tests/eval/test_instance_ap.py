"""Instance AP (ScanNet evaluator rules) on hand-built scenes with hand-computed answers."""

from __future__ import annotations

import math

import numpy as np
import pytest

from online3d.eval.instance import IOU_THRESHOLDS, InstanceEvaluator, average_precision

# A scene of 1000 points: instance 1 (class 0) on points 0-199, instance 2 (class 0) on
# 200-399, instance 3 (class 1) on 400-599, a small instance 4 (class 1, 50 points) on
# 600-649, void (wall / floor) on 650-999.
N = 1000
IDS = np.zeros(N, dtype=np.int64)
SEM = np.full(N, -1, dtype=np.int64)
for inst, (a, b, c) in {
    1: (0, 200, 0),
    2: (200, 400, 0),
    3: (400, 600, 1),
    4: (600, 650, 1),
}.items():
    IDS[a:b], SEM[a:b] = inst, c


def mask(*ranges: tuple[int, int]) -> np.ndarray:
    m = np.zeros(N, dtype=bool)
    for a, b in ranges:
        m[a:b] = True
    return m


def run(preds: list[tuple[np.ndarray, float, int]], classes: int = 2) -> dict:
    ev = InstanceEvaluator(num_classes=classes, min_region_size=100)
    masks = np.stack([p[0] for p in preds]) if preds else np.zeros((0, N), bool)
    ev.add_scene(masks, [p[1] for p in preds], [p[2] for p in preds], IDS, SEM)
    return ev.compute()


def test_perfect_predictions_score_one():
    out = run([(mask((0, 200)), 0.9, 0), (mask((200, 400)), 0.8, 0), (mask((400, 600)), 0.7, 1)])
    assert out["AP"] == out["AP@0.5"] == out["AP@0.25"] == 1.0
    assert out["per_class"]["0"]["AP"] == 1.0


def test_no_predictions_score_zero_and_classes_without_gt_are_nan():
    out = run([], classes=3)
    assert out["AP@0.5"] == 0.0
    assert math.isnan(out["per_class"]["2"]["AP@0.5"])  # class 2 has no GT: left out


def test_duplicate_between_true_positives_costs_precision():
    """Detections TP 0.9, FP (duplicate of GT 1) 0.8, TP 0.7 on class 0. The evaluator's
    curve: (r, p) = (1, 2/3), (0.5, 0.5), (0.5, 1), artificial (0, 1); half-step widths
    0.25 each -> AP = (2/3 + 1/2 + 1 + 1) / 4 = 19/24."""
    out = run(
        [
            (mask((0, 200)), 0.9, 0),
            (mask((0, 190)), 0.8, 0),  # IoU 0.95 with GT 1: a second match
            (mask((200, 400)), 0.7, 0),
            (mask((400, 600)), 0.9, 1),
        ]
    )
    assert out["per_class"]["0"]["AP@0.5"] == pytest.approx(19 / 24)
    assert out["per_class"]["1"]["AP@0.5"] == 1.0


def test_unmatched_prediction_on_void_is_ignored_elsewhere_false():
    base = [(mask((0, 200)), 0.5, 0), (mask((200, 400)), 0.5, 0), (mask((400, 600)), 0.5, 1)]
    on_void = run(base + [(mask((650, 900)), 0.9, 0)])
    assert on_void["per_class"]["0"]["AP@0.5"] == 1.0
    # the same false prediction on class-1 points (not void) is a false positive for class 0:
    # detections FP 0.9, TP 0.5, TP 0.5 -> curve (r, p) = (1, 2/3), (0, 0), artificial (0, 1):
    # widths 0.5, 0.5, 0 -> AP = 1/3
    on_other = run(base + [(mask((400, 600)), 0.9, 0)])
    assert on_other["per_class"]["0"]["AP@0.5"] == pytest.approx(1 / 3)


def test_small_gt_and_small_predictions_take_no_part():
    # GT 4 (50 points) is no false negative; a prediction on it is ignored, not false
    out = run([(mask((400, 600)), 0.5, 1), (mask((600, 650), (650, 700)), 0.9, 1)])
    assert out["per_class"]["1"]["AP@0.5"] == 1.0
    # a 99-point prediction is dropped before matching: GT 1 stays unmatched
    small = run([(mask((0, 99)), 0.9, 0), (mask((200, 400)), 0.9, 0)])
    assert small["per_class"]["0"]["AP@0.25"] == pytest.approx(0.5)


def test_iou_must_exceed_the_threshold():
    # 100 of GT 1's 200 points and nothing else: IoU exactly 0.5
    out = run([(mask((0, 100)), 0.9, 0), (mask((200, 400)), 0.9, 0)])
    assert out["per_class"]["0"]["AP@0.5"] < 1.0
    assert out["per_class"]["0"]["AP@0.25"] == 1.0
    assert len(IOU_THRESHOLDS) == 10 and IOU_THRESHOLDS[-1] == 0.25


def test_ap_is_the_mean_over_0_5_to_0_9():
    # 180 of 200 points: IoU 0.9 -> matches up to 0.85, not at 0.9 (strictly greater)
    out = run([(mask((0, 180)), 0.9, 0), (mask((200, 400)), 0.9, 0), (mask((400, 600)), 0.9, 1)])
    # class 0 at 0.9: one TP one FP (both 0.9) -> curve (0.5, 0.5), artificial (0, 1):
    # widths 0.25, 0.25 -> 0.375; eight thresholds at 1
    c0 = (8 * 1.0 + 0.375) / 9
    assert out["per_class"]["0"]["AP"] == pytest.approx(c0)
    assert out["AP"] == pytest.approx((c0 + 1.0) / 2)


def _naive_ap(scores: np.ndarray, true: np.ndarray, fn: int) -> float:
    """The evaluator's curve, point by point: at each distinct score t, detections >= t."""
    pts = []
    for t in np.unique(scores):
        keep = scores >= t
        tp, fp = int(true[keep].sum()), int((~true[keep]).sum())
        total = int(true.sum()) + fn
        pts.append((tp / (tp + fp), tp / total if total else 0.0))
    pts.append((1.0, 0.0))
    p = np.array([a for a, _ in pts])
    r = np.array([b for _, b in pts])
    ext = np.concatenate([[r[0]], r, [0.0]])
    return float(sum(p[i] * 0.5 * (ext[i] - ext[i + 2]) for i in range(len(p))))


@pytest.mark.parametrize("seed", range(5))
def test_average_precision_equals_the_pointwise_curve(seed):
    rng = np.random.default_rng(seed)
    scores = rng.choice([0.1, 0.3, 0.5, 0.7, 0.9], size=20)  # ties on purpose
    true = rng.random(20) < 0.5
    fn = int(rng.integers(0, 4))
    assert average_precision(scores, true, fn) == pytest.approx(_naive_ap(scores, true, fn))


def test_inputs_that_do_not_agree_are_refused():
    ev = InstanceEvaluator()
    with pytest.raises(ValueError, match="must be"):
        ev.add_scene(np.zeros((1, 5), bool), [0.5], [0], IDS, SEM)
    with pytest.raises(ValueError, match="do not agree"):
        ev.add_scene(np.zeros((1, N), bool), [0.5, 0.4], [0], IDS, SEM)
