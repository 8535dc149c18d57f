"""Values of the §4 metrics: nuscenes-devkit agreement, hand-computed and analytic cases."""

from __future__ import annotations

import math

import pytest
import torch

from inmp import PEDESTRIAN, VEHICLE
from inmp.core.boxes import boxes_overlap
from inmp.metrics import (
    ClosedLoopStats,
    DetectionAP,
    MetricInputError,
    MinMSD,
    PlanCollisionRate,
    PlanningL2,
    PredictionL2,
    constant_velocity,
    headings_from_xy,
    match_detections,
)

DEVKIT_NAME = {VEHICLE: "car", PEDESTRIAN: "pedestrian"}
THRESHOLDS = (0.5, 1.0, 2.0, 4.0)


def _random_scene(g: torch.Generator, B: int, D: int, N: int, noise: float, tie_scores: bool):
    gt_boxes = torch.rand(B, N, 7, generator=g) * 12
    gt_cls = torch.randint(1, 3, (B, N), generator=g)
    gt_valid = torch.rand(B, N, generator=g) < 0.7
    src = torch.randint(0, N, (B, D), generator=g)
    pred_boxes = (
        gt_boxes.gather(1, src[..., None].expand(-1, -1, 7))
        + torch.randn(B, D, 7, generator=g) * noise
    )
    # Mostly the source GT's class, sometimes the other one.
    flip = torch.rand(B, D, generator=g) < 0.2
    pred_cls = torch.where(flip, 3 - gt_cls.gather(1, src), gt_cls.gather(1, src))
    pred_valid = torch.rand(B, D, generator=g) < 0.85
    pred_scores = torch.rand(B, D, generator=g)
    if tie_scores:
        pred_scores = (pred_scores * 4).round() / 4
    return pred_boxes, pred_scores, pred_cls, pred_valid, gt_boxes, gt_cls, gt_valid


def _devkit_aps(pred_boxes, pred_scores, pred_cls, pred_valid, gt_boxes, gt_cls, gt_valid) -> dict:
    """Per-class AP from nuscenes-devkit's accumulate + calc_ap (samples inserted in order)."""
    pytest.importorskip("nuscenes")  # the optional [nuscenes] / [dev] extra
    from nuscenes.eval.common.data_classes import EvalBoxes
    from nuscenes.eval.common.utils import center_distance
    from nuscenes.eval.detection.algo import accumulate, calc_ap
    from nuscenes.eval.detection.data_classes import DetectionBox

    gtb, pdb = EvalBoxes(), EvalBoxes()
    unit = dict(size=(1.0, 1.0, 1.0), rotation=(1.0, 0.0, 0.0, 0.0))
    for b in range(gt_boxes.shape[0]):
        tok = f"sample{b}"
        gtb.add_boxes(
            tok,
            [
                DetectionBox(
                    tok,
                    (float(gt_boxes[b, n, 0]), float(gt_boxes[b, n, 1]), 0.0),
                    detection_name=DEVKIT_NAME[int(gt_cls[b, n])],
                    **unit,
                )
                for n in range(gt_boxes.shape[1])
                if gt_valid[b, n]
            ],
        )
        pdb.add_boxes(
            tok,
            [
                DetectionBox(
                    tok,
                    (float(pred_boxes[b, d, 0]), float(pred_boxes[b, d, 1]), 0.0),
                    detection_name=DEVKIT_NAME[int(pred_cls[b, d])],
                    detection_score=float(pred_scores[b, d]),
                    **unit,
                )
                for d in range(pred_boxes.shape[1])
                if pred_valid[b, d]
            ],
        )
    out = {}
    for th in THRESHOLDS:
        for c, name in ((VEHICLE, "vehicle"), (PEDESTRIAN, "pedestrian")):
            out[f"AP_{name}@{th:.1f}"] = calc_ap(
                accumulate(gtb, pdb, DEVKIT_NAME[c], center_distance, th), 0.1, 0.1
            )
    return out


@pytest.mark.parametrize(
    "seed,B,D,N,noise,ties",
    [
        (0, 6, 12, 8, 0.6, False),
        (1, 4, 20, 10, 1.0, False),
        (2, 3, 3, 2, 0.4, False),  # few boxes: short recall curves
        (3, 8, 10, 5, 0.8, True),  # tied scores: the devkit's tie order must be reproduced
        (4, 5, 25, 4, 2.0, True),
    ],
)
def test_detection_ap_equals_devkit(seed, B, D, N, noise, ties):
    g = torch.Generator().manual_seed(seed)
    data = _random_scene(g, B, D, N, noise, ties)
    metric = DetectionAP(thresholds=THRESHOLDS)
    # Two updates: the cat states must join batches.
    half = B // 2
    metric.update(*(t[:half] for t in data))
    metric.update(*(t[half:] for t in data))
    got = metric.compute()
    want = _devkit_aps(*data)
    diffs = [abs(float(got[k]) - v) for k, v in want.items()]
    assert max(diffs) < 1e-6, {k: (float(got[k]), v) for k, v in want.items()}
    assert any(v > 0 for v in want.values())  # the case is not trivially all-zero


def _hand_case():
    """One sample, 2 vehicle GT at (0, 0) and (10, 0); 3 vehicle predictions."""
    gt_boxes = torch.zeros(1, 2, 7)
    gt_boxes[0, 1, 0] = 10.0
    pred_boxes = torch.zeros(1, 3, 7)
    pred_boxes[0, :, :2] = torch.tensor([[0.2, 0.0], [5.0, 5.0], [10.3, 0.0]])
    scores = torch.tensor([[0.9, 0.8, 0.7]])
    cls = torch.full((1, 3), VEHICLE)
    gt_cls = torch.full((1, 2), VEHICLE)
    return (
        pred_boxes,
        scores,
        cls,
        torch.ones(1, 3, dtype=torch.bool),
        gt_boxes,
        gt_cls,
        torch.ones(1, 2, dtype=torch.bool),
    )


def test_detection_ap_hand_computed():
    metric = DetectionAP(thresholds=(1.0, 0.25))
    metric.update(*_hand_case())
    out = metric.compute()
    # 1 m: TP (0.2 m), FP, TP (0.3 m) -> precision [1, 1/2, 2/3] at recall [.5, .5, 1].
    # Interpolated at r = 0.11..1.00 (the devkit skips r = 0.10):
    #   r in 0.11..0.49 (39 points): precision 1 (left of the first recall)      -> 39 * 0.9
    #   r = 0.50: numpy takes the last point of the flat run, precision 1/2     -> 0.4
    #   r in 0.51..1.00 (50 points): 1/2 + (r - 1/2) / 3 -> sum(p - 0.1) = 50 * 0.4 + 12.75 / 3
    #   AP = (35.1 + 0.4 + 24.25) / 90 / 0.9 = 59.75 / 81
    assert float(out["AP_vehicle@1.0"]) == pytest.approx(59.75 / 81, abs=1e-12)
    # 0.25 m: the 0.3 m prediction misses -> precision [1, 1/2, 1/3], recall stays 0.5:
    #   39 * 0.9 + (1/3 - 0.1), nothing above recall 0.5 -> AP = (35.1 + 0.7/3) / 81
    assert float(out["AP_vehicle@0.25"]) == pytest.approx((35.1 + 0.7 / 3) / 81, abs=1e-12)
    # No pedestrian GT: NaN, and mAP is the vehicle AP alone.
    assert math.isnan(float(out["AP_pedestrian@1.0"]))
    assert float(out["mAP@1.0"]) == pytest.approx(59.75 / 81, abs=1e-12)


def test_detection_ap_class_with_gt_but_no_predictions_counts_zero():
    pred_boxes, scores, cls, pv, gt_boxes, gt_cls, gv = _hand_case()
    gt_cls[0, 1] = PEDESTRIAN  # the (10, 0) GT is now a pedestrian nobody predicts
    metric = DetectionAP()
    metric.update(pred_boxes, scores, cls, pv, gt_boxes, gt_cls, gv)
    out = metric.compute()
    assert float(out["AP_pedestrian@1.0"]) == 0.0
    assert float(out["mAP@1.0"]) == pytest.approx(float(out["AP_vehicle@1.0"]) / 2)


def test_detection_ap_rejects_bad_shapes():
    data = list(_hand_case())
    data[1] = data[1][:, :2]
    with pytest.raises(MetricInputError, match="pred_scores"):
        DetectionAP().update(*data)


def test_match_detections_greedy_by_score_one_to_one():
    # GT A (0, 0), B (0.8, 0), C (50, 0). Det 1 (score 0.9) at (0.5, 0) goes first and takes
    # its nearest, B (0.3 m), although A is within 1 m too; det 0 (0.5) at (0.1, 0) takes A;
    # det 2 (0.3) at (0.9, 0) finds both taken. Det 3 (0.99) is a pedestrian: no such GT.
    gt = torch.zeros(1, 3, 7)
    gt[0, 1, 0] = 0.8
    gt[0, 2, 0] = 50.0
    det = torch.zeros(1, 4, 7)
    det[0, :, 0] = torch.tensor([0.1, 0.5, 0.9, 0.0])
    scores = torch.tensor([[0.5, 0.9, 0.3, 0.99]])
    det_cls = torch.tensor([[VEHICLE, VEHICLE, VEHICLE, PEDESTRIAN]])
    m = match_detections(
        det,
        scores,
        det_cls,
        torch.ones(1, 4, dtype=torch.bool),
        gt,
        torch.full((1, 3), VEHICLE),
        torch.ones(1, 3, dtype=torch.bool),
    )
    assert m.tolist() == [[0, 1, -1]]


def test_prediction_l2_345_on_matched_agents_only():
    F = 8
    gt_boxes = torch.zeros(1, 3, 7)
    gt_boxes[0, :, 0] = torch.tensor([0.0, 20.0, 40.0])
    gt_cls = torch.tensor([[VEHICLE, VEHICLE, PEDESTRIAN]])
    gt_future = torch.randn(1, 3, F, 2)
    det = torch.zeros(1, 2, 7)
    det[0, :, 0] = torch.tensor([0.5, 40.2])  # near agent 0; near agent 2 but wrong class
    det_cls = torch.tensor([[VEHICLE, VEHICLE]])
    pred_traj = gt_future[:, [0, 2]].clone()
    pred_traj[0, 0, -1] += torch.tensor([3.0, 4.0])
    pred_traj[0, 0, 2] += torch.tensor([0.0, 1.0])
    metric = PredictionL2(num_steps=F)
    fields = dict(
        pred_boxes=det,
        pred_scores=torch.ones(1, 2),
        pred_cls=det_cls,
        pred_valid=torch.ones(1, 2, dtype=torch.bool),
        gt_boxes=gt_boxes,
        gt_cls=gt_cls,
        gt_valid=torch.ones(1, 3, dtype=torch.bool),
    )
    metric.update(pred_traj, gt_future, torch.ones(1, 3, F, dtype=torch.bool), **fields)
    out = metric.compute()
    assert float(out["L2"]) == pytest.approx(5.0) and float(out["L2@4.0s"]) == pytest.approx(5.0)
    assert float(out["L2@1.5s"]) == pytest.approx(1.0)
    assert float(out["L2@0.5s"]) == pytest.approx(0.0, abs=1e-6)
    assert float(out["L2_agents"]) == 1.0
    # Same through an explicit match; an invalid last step drops the agent there (NaN).
    m2 = PredictionL2(num_steps=F)
    valid = torch.ones(1, 3, F, dtype=torch.bool)
    valid[0, 0, -1] = False
    m2.update(pred_traj, gt_future, valid, match=match_detections(**fields))
    out2 = m2.compute()
    assert math.isnan(float(out2["L2"])) and float(out2["L2@1.5s"]) == pytest.approx(1.0)
    with pytest.raises(MetricInputError, match="missing"):
        PredictionL2(num_steps=F).update(pred_traj, gt_future, valid, pred_boxes=det)


def test_constant_velocity_analytic_and_exact_on_constant_velocity_agents():
    boxes = torch.tensor([[1.0, 2.0, 2.0, 4.0, 0.3, 3.0, -1.0]])
    cv = constant_velocity(boxes, num_steps=4, dt=0.5)
    want = torch.tensor([[[1 + 1.5 * k, 2 - 0.5 * k] for k in range(1, 5)]])
    assert cv.shape == (1, 4, 2) and torch.allclose(cv, want)
    # The Table 2 floor is exact for agents that keep their velocity.
    gt = torch.randn(2, 5, 7)
    fut = constant_velocity(gt, 8)
    metric = PredictionL2()
    metric.update(
        constant_velocity(gt, 8),
        fut,
        torch.ones(2, 5, 8, dtype=torch.bool),
        pred_boxes=gt,
        pred_scores=torch.rand(2, 5),
        pred_cls=torch.ones(2, 5, dtype=torch.long),
        pred_valid=torch.ones(2, 5, dtype=torch.bool),
        gt_boxes=gt,
        gt_cls=torch.ones(2, 5, dtype=torch.long),
        gt_valid=torch.ones(2, 5, dtype=torch.bool),
    )
    assert float(metric.compute()["L2"]) == pytest.approx(0.0, abs=1e-6)
    with pytest.raises(MetricInputError, match="boxes"):
        constant_velocity(torch.zeros(3, 5), 8)


def test_min_msd_hand_computed_and_brute_force():
    # Scene 0: all valid, A = 2, F = 2, GT zeros.
    #   sample 0: agent 0 off by (1, 0) at both steps -> sum 2 / (2 * 2) = 0.5
    #   sample 1: every point off by (1, 1)          -> sum 8 / 4       = 2
    # Scene 1: agent 1 invalid. sample 0: agent 0 off (2, 0) -> 8 / 2 = 4; sample 1 off
    #   (1, 0) -> 2 / 2 = 1; agent 1's huge error is ignored. minMSD = (0.5 + 1) / 2.
    s = torch.zeros(2, 2, 2, 2, 2)
    s[0, 0, 0, :, 0] = 1.0
    s[0, 1] = 1.0
    s[1, 0, 0, :, 0] = 2.0
    s[1, 1, 0, :, 0] = 1.0
    s[1, :, 1] = 100.0
    metric = MinMSD(num_samples=2)
    metric.update(s, torch.zeros(2, 2, 2, 2), torch.tensor([[True, True], [True, False]]))
    out = metric.compute()
    assert float(out["minMSD"]) == pytest.approx(0.75) and float(out["minMSD_scenes"]) == 2

    g = torch.Generator().manual_seed(0)
    s, gt = torch.randn(3, 12, 5, 8, 2, generator=g), torch.randn(3, 5, 8, 2, generator=g)
    s, gt = s.double(), gt.double()
    ref = (
        sum(min(float(((s[b, k] - gt[b]) ** 2).sum()) / 40 for k in range(12)) for b in range(3))
        / 3
    )
    m = MinMSD()
    m.update(s, gt, torch.ones(3, 5, dtype=torch.bool))
    assert float(m.compute()["minMSD"]) == pytest.approx(ref, rel=1e-9)
    with pytest.raises(MetricInputError, match="max_agents"):
        m.update(
            torch.zeros(1, 12, 6, 8, 2), torch.zeros(1, 6, 8, 2), torch.ones(1, 6, dtype=torch.bool)
        )


def _corners(box: list[float]) -> list[tuple[float, float]]:
    x, y, w, l, yaw = box
    c, s = math.cos(yaw), math.sin(yaw)
    return [
        (x + c * dl - s * dw, y + s * dl + c * dw)
        for dl, dw in ((l / 2, w / 2), (-l / 2, w / 2), (-l / 2, -w / 2), (l / 2, -w / 2))
    ]


def _brute_overlap(a: list[float], b: list[float]) -> bool:
    """Rectangles overlap iff a corner of one lies inside the other or two edges cross."""
    pa, pb = _corners(a), _corners(b)

    def inside(p, poly):
        signs = [
            (q2[0] - q1[0]) * (p[1] - q1[1]) - (q2[1] - q1[1]) * (p[0] - q1[0])
            for q1, q2 in zip(poly, poly[1:] + poly[:1])
        ]
        return all(v >= 0 for v in signs) or all(v <= 0 for v in signs)

    def cross(p1, p2, q1, q2):
        def o(a_, b_, c_):
            return (b_[0] - a_[0]) * (c_[1] - a_[1]) - (b_[1] - a_[1]) * (c_[0] - a_[0])

        return o(p1, p2, q1) * o(p1, p2, q2) < 0 and o(q1, q2, p1) * o(q1, q2, p2) < 0

    return (
        any(inside(p, pb) for p in pa)
        or any(inside(p, pa) for p in pb)
        or any(
            cross(p1, p2, q1, q2)
            for p1, p2 in zip(pa, pa[1:] + pa[:1])
            for q1, q2 in zip(pb, pb[1:] + pb[:1])
        )
    )


def test_boxes_overlap_sat_against_brute_force():
    # Axis-aligned bounding boxes overlap, oriented boxes do not (diamond beside a square).
    a = torch.tensor([0.0, 0.0, 2.0, 2.0, 0.0])
    assert not bool(boxes_overlap(a, torch.tensor([2.3, 2.3, 2.0, 2.0, math.pi / 4])))
    assert bool(boxes_overlap(a, torch.tensor([2.2, 0.0, 2.0, 2.0, math.pi / 4])))
    g = torch.Generator().manual_seed(0)
    boxes_a = torch.cat(
        [
            torch.rand(400, 2, generator=g) * 8 - 4,
            torch.rand(400, 2, generator=g) * 4 + 0.5,
            torch.rand(400, 1, generator=g) * 2 * math.pi,
        ],
        1,
    ).double()
    boxes_b = boxes_a[torch.randperm(400, generator=g)]
    got = boxes_overlap(boxes_a, boxes_b)
    want = [_brute_overlap(a_.tolist(), b_.tolist()) for a_, b_ in zip(boxes_a, boxes_b)]
    assert got.tolist() == want and 50 < sum(want) < 350


def test_headings_from_xy_keeps_heading_when_still():
    xy = torch.tensor([[[1.0, 0.0], [1.0, 1.0], [1.0, 1.0], [0.0, 1.0]]])
    assert torch.allclose(
        headings_from_xy(xy), torch.tensor([[0.0, math.pi / 2, math.pi / 2, math.pi]])
    )


def test_plan_collision_rate_overlapping_vs_separated():
    F = 4
    plan = torch.zeros(2, F, 2)
    plan[:, :, 0] = torch.arange(1, F + 1) * 2.0  # straight ahead at 4 m/s
    ego_size = torch.tensor([[2.0, 4.0], [2.0, 4.0]])
    agents = torch.zeros(2, 1, F, 3)
    # Parked on the path, spanning x in [4.5, 8.5]: the ego spans [0, 4] at step 0, [2, 6] at 1.
    agents[0, 0, :, 0] = 6.5
    agents[1, 0, :, :2] = torch.tensor([6.5, 2.5])  # beside the path: y in [1.5, 3.5] vs [-1, 1]
    size = torch.tensor([[[2.0, 4.0]], [[2.0, 4.0]]])
    metric = PlanCollisionRate(num_steps=F)
    metric.update(plan, ego_size, agents, torch.ones(2, 1, F, dtype=torch.bool), size)
    out = metric.compute()
    assert float(out["plan_collision_rate"]) == 0.5
    assert float(out["plan_collision_rate@0.5s"]) == 0.0
    assert float(out["plan_collision_rate@1.0s"]) == 0.5
    # Invalid agent steps never collide.
    m2 = PlanCollisionRate(num_steps=F)
    m2.update(plan, ego_size, agents, torch.zeros(2, 1, F, dtype=torch.bool), size)
    assert float(m2.compute()["plan_collision_rate"]) == 0.0


def test_planning_l2_single_step_and_running_mean():
    F = 4
    expert = torch.zeros(1, F, 3)
    plan = torch.zeros(1, F, 3)
    plan[0, :, 0] = torch.tensor([1.0, 2.0, 0.0, 3.0])
    plan[0, -1, 1] = 4.0  # last step off by (3, 4) -> 5
    metric = PlanningL2(num_steps=F)
    metric.update(plan, expert)
    out = metric.compute()
    assert [float(out[f"plan_L2@{t}s"]) for t in ("0.5", "1.0", "1.5", "2.0")] == pytest.approx(
        [1, 2, 0, 5]
    )
    assert [float(out[f"plan_L2_avg@{t}s"]) for t in ("0.5", "1.0", "1.5", "2.0")] == pytest.approx(
        [1, 1.5, 1, 2]
    )


def test_closed_loop_stats():
    eps = [
        dict(
            success=True,
            collision=False,
            offroad=False,
            timeout=False,
            on_route_time=9.0,
            drive_time=10.0,
            plan_times=[0.01, 0.02, 0.03, 0.04],
        ),
        dict(
            success=False,
            collision=True,
            offroad=False,
            timeout=False,
            on_route_time=5.0,
            drive_time=10.0,
            plan_times=[0.05, 0.06, 0.07],
        ),
        dict(
            success=True,
            collision=False,
            offroad=False,
            timeout=False,
            on_route_time=20.0,
            drive_time=20.0,
            plan_times=[0.08, 0.09, 0.10],
        ),
        dict(
            success=False,
            collision=False,
            offroad=False,
            timeout=True,
            on_route_time=0.0,
            drive_time=0.0,
            plan_times=[],
        ),
    ]
    m = ClosedLoopStats()
    m.update(eps[0])
    m.update(eps[1:])
    out = m.compute()
    assert float(out["SR"]) == 0.5 and float(out["episodes"]) == 4
    assert float(out["RL"]) == pytest.approx(34.0 / 40.0)  # pooled over driving time
    assert float(out["collision_rate"]) == 0.25 and float(out["timeout_rate"]) == 0.25
    assert float(out["time_median"]) == pytest.approx(0.055)  # 10 times: mean of 5th and 6th
    assert float(out["time_p90"]) == pytest.approx(0.091)  # position 8.1: 0.09 + 0.1 * 0.01
    with pytest.raises(MetricInputError, match="success"):
        m.update(dict(eps[1], success=True))
    with pytest.raises(MetricInputError, match="lacks"):
        m.update({"success": True})


def test_no_detections_at_all():
    gt_boxes, gt_cls, gt_valid = (
        torch.zeros(2, 3, 7),
        torch.full((2, 3), VEHICLE),
        torch.ones(2, 3, dtype=torch.bool),
    )
    empty = dict(
        pred_boxes=torch.zeros(2, 0, 7),
        pred_scores=torch.zeros(2, 0),
        pred_cls=torch.zeros(2, 0, dtype=torch.long),
        pred_valid=torch.zeros(2, 0, dtype=torch.bool),
    )
    ap = DetectionAP()
    ap.update(**empty, gt_boxes=gt_boxes, gt_cls=gt_cls, gt_valid=gt_valid)
    out = ap.compute()
    assert float(out["AP_vehicle@1.0"]) == 0.0 and math.isnan(float(out["AP_pedestrian@1.0"]))
    l2 = PredictionL2()
    l2.update(
        torch.zeros(2, 0, 8, 2),
        torch.zeros(2, 3, 8, 2),
        torch.ones(2, 3, 8, dtype=torch.bool),
        **empty,
        gt_boxes=gt_boxes,
        gt_cls=gt_cls,
        gt_valid=gt_valid,
    )
    assert float(l2.compute()["L2_agents"]) == 0.0
