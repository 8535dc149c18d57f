"""The open-loop floors: hand-computed values of each helper and of OpenLoopMetrics' new keys.

One scene (B = 1, F = 8 at 0.5 s, K = 3) built by hand; every expected number is worked out in
the comments from the last waypoints alone (the @4.0s keys read the last step only).
"""

from __future__ import annotations

import math
from types import SimpleNamespace

import pytest
import torch

from inmp import VEHICLE
from inmp.lit.evaluation import OpenLoopMetrics
from inmp.metrics import (
    MetricInputError,
    PlanningL2,
    PredictionL2,
    best_candidate,
    constant_velocity,
    ego_constant_velocity,
    invert_index,
    random_candidate,
)
from inmp.model.detection import Detections
from inmp.model.inmp import InmpOutput, Nodes
from inmp.model.planner import PlanOutput

F, DT = 8, 0.5


def _line(x: float, y: float, x0: float = 0.0, y0: float = 0.0) -> torch.Tensor:
    """[F, 3]: evenly from (x0, y0) to (x, y) at the last step, yaw 0."""
    s = torch.arange(1, F + 1, dtype=torch.float32) / F
    return torch.stack([x0 + (x - x0) * s, y0 + (y - y0) * s, torch.zeros(F)], -1)


def _cands(*lasts: tuple[float, float]) -> torch.Tensor:
    """[K, F, 3] candidates from the origin to each last point."""
    return torch.stack([_line(*p) for p in lasts])


def test_constant_velocity_floor_hand_computed():
    # an agent at (0, 0) with velocity (2, 0): at 4 s it is at (8, 0); GT (8, 3) -> L2 = 3
    box = torch.tensor([[[0.0, 0.0, 2.0, 4.0, 0.0, 2.0, 0.0]]])
    cv = constant_velocity(box, F, DT)
    assert cv[0, 0, -1].tolist() == [8.0, 0.0]
    gt = _line(8.0, 3.0)[None, None, :, :2]
    m = PredictionL2(num_steps=F, dt=DT)
    m.update(cv, gt, torch.ones(1, 1, F, dtype=torch.bool), match=torch.tensor([[0]]))
    assert float(m.compute()["L2@4.0s"]) == pytest.approx(3.0)


def test_ego_constant_velocity_hand_computed():
    # 3 m/s straight along x: (12, 0) at 4 s; the expert at (12, 4) -> 4
    plan = ego_constant_velocity(torch.tensor([3.0]), F, DT)
    assert (
        plan.shape == (1, F, 2)
        and plan[0, -1].tolist() == [12.0, 0.0]
        and plan[0, 0].tolist() == [1.5, 0.0]
    )
    m = PlanningL2(num_steps=F, dt=DT)
    m.update(plan, _line(12.0, 4.0)[None])
    assert float(m.compute()["plan_L2@4.0s"]) == pytest.approx(4.0)


def test_best_candidate_minimises_the_last_step_only():
    target = _line(8.0, 3.0)
    # last-step errors 2, 0.5, 1; candidate 2 matches the target everywhere but the last step,
    # so it has the least mean error (1/8 against 0.5 * 4.5/8): only the last step decides
    far_end = target.clone()
    far_end[-1, :2] = torch.tensor([8.0, 4.0])
    cand = torch.stack([_line(8.0, 1.0), _line(8.0, 3.5), far_end])
    best = best_candidate(cand, target)
    assert torch.equal(best, cand[1, :, :2])
    # leading dims are kept: [2, K, F, 3] -> [2, F, 2], each row its own minimum
    both = best_candidate(torch.stack([cand, cand.flip(0)]), torch.stack([target, _line(8.0, 1.0)]))
    assert torch.equal(both[0], cand[1, :, :2]) and torch.equal(both[1], cand[0, :, :2])
    with pytest.raises(MetricInputError, match="best_candidate"):
        best_candidate(cand, target[:4])


def test_random_candidate_is_a_member_and_reproducible():
    # 200 rows, each the same K = 3 set with last points (1, 0), (2, 0), (3, 0)
    cand = _cands((1.0, 0.0), (2.0, 0.0), (3.0, 0.0)).expand(200, -1, -1, -1)
    a = random_candidate(cand, torch.Generator().manual_seed(7))
    b = random_candidate(cand, torch.Generator().manual_seed(7))
    assert a.shape == (200, F, 2) and torch.equal(a, b)
    ends = a[:, -1, 0]
    assert set(ends.tolist()) == {1.0, 2.0, 3.0}  # only members, and every member is drawn
    # each row is exactly one whole candidate, and the draw is torch.randint's with that seed
    k = torch.randint(3, (200,), generator=torch.Generator().manual_seed(7))
    assert torch.equal(a, cand[torch.arange(200), k, :, :2])
    assert not torch.equal(a, random_candidate(cand, torch.Generator().manual_seed(8)))


def test_invert_index():
    src = torch.tensor([[2, -1, 0], [-1, -1, 1]])
    assert invert_index(src, 4).tolist() == [[2, -1, 0, -1], [-1, 2, -1, -1]]
    assert invert_index(invert_index(src, 4), 3).tolist() == src.tolist()


# --- OpenLoopMetrics on a hand-built output ---------------------------------------------------
def _batch() -> SimpleNamespace:
    """GT agents: a0 at (0, 0) moving (2, 0), ends at (8, 3); a1 at (20, 0) moving (0, 1), ends
    at (23, 8); a2 at (40, 0) with an unknown first step. Ego at 3 m/s, the expert ends at
    (12, 4)."""
    boxes = torch.tensor(
        [[[0.0, 0, 2, 4, 0, 2, 0], [20.0, 0, 2, 4, 0, 0, 1], [40.0, 0, 2, 4, 0, 0, 0]]]
    )
    fut = torch.stack([_line(8.0, 3.0), _line(23.0, 8.0, 20.0), _line(40.0, 0.0, 40.0)])[None]
    fut_ok = torch.ones(1, 3, F, dtype=torch.bool)
    fut_ok[0, 2, 0] = False  # only the whole-future rule drops a2 (its last step is known)
    return SimpleNamespace(
        agent_boxes=boxes,
        agent_cls=torch.full((1, 3), VEHICLE),
        agent_valid=torch.ones(1, 3, dtype=torch.bool),
        agent_future=fut,
        agent_future_valid=fut_ok,
        ego_future=_line(12.0, 4.0)[None],
        ego_speed=torch.tensor([3.0]),
        ego_size=torch.tensor([[2.0, 4.0]]),
    )


def _output(
    cand: torch.Tensor,
    source: torch.Tensor,
    ego_index: int,
    predictions: list[int],
    detections: Detections | None = None,
) -> InmpOutput:
    """An InmpOutput with only what OpenLoopMetrics reads (cand [1, V, K, F, 3])."""
    B, V, K = cand.shape[:3]
    N = V - 1
    valid = torch.cat([torch.ones(B, 1, dtype=torch.bool), source >= 0], 1)
    nodes = Nodes(
        torch.zeros(B, V, 4),
        torch.ones(B, V, 2),
        torch.full((B, V), VEHICLE),
        valid,
        torch.zeros(B, V, F, 3),
        torch.zeros(B, V, dtype=torch.bool),
        source,
    )
    pred = torch.tensor([predictions])
    plan = PlanOutput(
        torch.tensor([ego_index]),
        torch.zeros(B, K),
        torch.full((B, V, K), 1 / K),
        None,
        None,
        torch.full((B, N, K), 1 / K),
        pred,
        torch.cat([torch.tensor([[ego_index]]), pred], 1),
    )
    return InmpOutput(None, None, None, nodes, cand, None, None, None, None, plan, detections)


def _learned() -> InmpOutput:
    """Detections d0 at (0, 0) moving (2, 1) (matches a0; CV ends at (8, 4)) and d1 at (60, 0)
    (a false positive). a0's node candidates end at (8, 1), (8, 3.5), (0, 0): L2 2, 0.5, sqrt 73;
    it predicts candidate 0. Ego candidates end at (10, 4), (12, 5), (0, 0): L2 2, 1, sqrt 160;
    the plan is candidate 0."""
    dets = Detections(
        torch.tensor([[[0.0, 0, 2, 4, 0, 2, 1], [60.0, 0, 2, 4, 0, 0, 0]]]),
        torch.tensor([[0.9, 0.8]]),
        torch.full((1, 2), VEHICLE),
        torch.ones(1, 2, dtype=torch.bool),
    )
    cand = torch.stack(
        [
            _cands((10, 4), (12, 5), (0, 0)),
            _cands((8, 1), (8, 3.5), (0, 0)),
            _cands((60, 0), (61, 0), (62, 0)),
        ]
    )[None]
    return _output(cand, torch.tensor([[0, 1]]), ego_index=0, predictions=[0, 1], detections=dets)


def _privileged() -> InmpOutput:
    """Actors a0, a1, a2. a0's candidates end at (8, 3), (8, 5), (8, 7): L2 0, 2, 4; a1's at
    (23, 9), (23, 11), (20, 4): L2 1, 3, 5; a2's are far off but a2 has no full future. They
    predict 1, 2, 0. The plan is ego candidate 0, ending at (12, 7): L2 3."""
    cand = torch.stack(
        [
            _cands((12, 7), (12, 4), (0, 0)),
            _cands((8, 3), (8, 5), (8, 7)),
            _cands((23, 9), (23, 11), (20, 4)),
            _cands((99, 99), (99, 99), (99, 99)),
        ]
    )[None]
    return _output(cand, torch.tensor([[0, 1, 2]]), ego_index=0, predictions=[1, 2, 0])


EXPECTED = {
    # matched detections: only a0 (through d0)
    "L2@4.0s": 2.0,
    "cv_L2@4.0s": 1.0,  # chosen (8, 1); CV of d0 (8, 4)
    "cv_gt_L2@4.0s": 3.0,  # CV of a0's GT state: (8, 0)
    "best_cand_L2@4.0s": 0.5,
    # the marginal mean (uniform marginals: the candidates' centroid (16/3, 1.5)) vs (8, 3)
    "mean_L2@4.0s": math.hypot(8 - 16 / 3, 1.5),
    # GT actors a0, a1 (a2 lacks its first step)
    "gt_actor_L2@4.0s": (2.0 + 5.0) / 2,
    "gt_actor_L2_agents": 2.0,
    "gt_actor_cv_gt_L2@4.0s": (3.0 + 5.0) / 2,  # (8, 0) vs (8, 3); (20, 4) vs (23, 8)
    "gt_actor_best_cand_L2@4.0s": (0.0 + 1.0) / 2,
    "gt_actor_mean_L2@4.0s": (2.0 + 1.0) / 2,  # centroids (8, 5) and (22, 8)
    # ego: CV (12, 0) vs (12, 4); plan candidate 0; the GT-actor plan
    "plan_L2@4.0s": 2.0,
    "ego_cv_L2@4.0s": 4.0,
    "ego_best_cand_L2@4.0s": 1.0,
    "gt_actor_plan_L2@4.0s": 3.0,
}
RANDOM = {  # each a mean over the agents of one member of each agent's candidate L2s
    "random_cand_L2@4.0s": {2.0, 0.5, math.sqrt(73)},
    "gt_actor_random_cand_L2@4.0s": {(a + b) / 2 for a in (0.0, 2.0, 4.0) for b in (1.0, 3.0, 5.0)},
    "ego_random_cand_L2@4.0s": {2.0, 1.0, math.sqrt(160)},
}


def _run(metrics: OpenLoopMetrics, with_gt: bool = True) -> dict[str, float]:
    metrics.update(_learned(), _batch(), out_gt=_privileged() if with_gt else None)
    return metrics.compute()


def test_open_loop_metrics_floors_hand_computed():
    m = OpenLoopMetrics(future=F, dt=DT)
    res = _run(m)
    for k, v in EXPECTED.items():
        assert res[k] == pytest.approx(v), k
    for k, members in RANDOM.items():
        assert any(res[k] == pytest.approx(v) for v in members), (k, res[k])
    # existing keys unchanged: the matched-set L2 is still the last step of the per-step series
    assert res["L2"] == res["L2@4.0s"] and res["L2_agents"] == 1.0
    # seeded: a fresh metric, and the same one after reset, draw the same random candidates
    again = _run(OpenLoopMetrics(future=F, dt=DT))
    m.reset()
    after_reset = _run(m)
    for k in RANDOM:
        assert again[k] == res[k] == after_reset[k]


def test_open_loop_metrics_without_out_gt_gives_nan_gt_actor_keys():
    res = _run(OpenLoopMetrics(future=F, dt=DT), with_gt=False)
    gt_keys = [k for k in res if k.startswith("gt_actor_")]
    assert len(gt_keys) == 7 and all(
        math.isnan(res[k]) for k in gt_keys if k != "gt_actor_L2_agents"
    )
    assert res["gt_actor_L2_agents"] == 0.0
    assert res["ego_best_cand_L2@4.0s"] == pytest.approx(1.0) and res[
        "cv_gt_L2@4.0s"
    ] == pytest.approx(3.0)


def test_ap_ranks_the_ap_detections_and_nothing_else_changes():
    """AP comes from ``ap_detections`` (InmpModule passes them at a low score threshold) when
    given; the prediction and planning metrics still use the planner's detections."""
    planner_only = _run(OpenLoopMetrics(future=F, dt=DT))
    b = _batch()
    perfect = Detections(b.agent_boxes, torch.ones(1, 3), b.agent_cls, b.agent_valid)
    m = OpenLoopMetrics(future=F, dt=DT)
    m.update(_learned(), b, out_gt=_privileged(), ap_detections=perfect)
    res = m.compute()
    assert planner_only["AP_vehicle@2.0"] < 0.5  # 1 of 3 cars found, and a false positive
    assert res["AP_vehicle@2.0"] == pytest.approx(1.0)
    for k in EXPECTED:
        assert res[k] == pytest.approx(planner_only[k]), k


def test_velocity_error_and_its_ego_velocity_floor_by_hand():
    from inmp.metrics import VelocityError

    m = VelocityError()
    det = torch.zeros(2, 3, 7)
    det[0, 0, 5:7] = torch.tensor([10.0, 0.0])
    det[0, 2, 5:7] = torch.tensor([3.0, 4.0])
    det[1, 1, 5:7] = torch.tensor([12.0, 1.0])
    gt = torch.zeros(2, 2, 7)
    gt[0, 0, 5:7] = torch.tensor([13.0, 4.0])  # det 2 matched: |(-10, 0)| = 10
    gt[0, 1, 5:7] = torch.tensor([10.0, 0.0])  # det 0 matched: 0
    gt[1, 0, 5:7] = torch.tensor([9.0, 1.0])  # det 1 matched: 3
    gt[1, 1, 5:7] = torch.tensor([50.0, 0.0])  # unmatched: not counted
    match = torch.tensor([[2, 0], [1, -1]])
    m.update(det, gt, match, torch.tensor([10.0, 9.0]))
    r = m.compute()
    assert float(r["vel_err"]) == pytest.approx((10 + 0 + 3) / 3)
    # floor: ego (10, 0) vs (13, 4) -> 5, vs (10, 0) -> 0; ego (9, 0) vs (9, 1) -> 1
    assert float(r["ego_vel_err"]) == pytest.approx((5 + 0 + 1) / 3)
    assert int(r["vel_err_agents"]) == 3
    m.reset()
    assert math.isnan(float(m.compute()["vel_err"]))
