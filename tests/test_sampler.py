"""Trajectory sampler: geometry of lines / arcs / spirals against closed forms, GT insertion."""

import math

import pytest
import torch

from inmp import PEDESTRIAN, VEHICLE
from inmp.model.sampler import (
    ARC,
    SPIRAL,
    STRAIGHT,
    CandidateParams,
    TrajectorySampler,
    curvature_at,
    insert_ground_truth,
    path_curvature,
)

STATE = torch.tensor(
    [[[0.0, 0.0, 0.0, 10.0], [5.0, -3.0, 0.7, 4.0], [-2.0, 1.0, -2.0, 0.0]]], dtype=torch.float64
)


def params(kind, accel, k0, dk):
    t = lambda v: torch.tensor(v, dtype=torch.float64).view(1, 1, -1)  # noqa: E731
    return CandidateParams(
        kind=torch.tensor(kind).view(1, 1, -1), accel=t(accel), kappa0=t(k0), dkappa=t(dk)
    )


def test_shapes_and_determinism():
    s = TrajectorySampler(num_candidates=30, future=6, dt=0.5)
    a = s.sample(STATE, torch.Generator().manual_seed(3))
    b = s.sample(STATE, torch.Generator().manual_seed(3))
    c = s.sample(STATE, torch.Generator().manual_seed(4))
    assert a.shape == (1, 3, 30, 6, 3)
    assert torch.equal(a, b) and not torch.equal(a, c)


def test_sampled_parameter_statistics():
    s = TrajectorySampler(num_candidates=400, max_curvature=0.3, max_lat_accel=4.0)
    st = STATE.expand(8, 3, 4)
    p = s.sample_params(st, torch.Generator().manual_seed(0))
    kept = (p.accel[..., :-1] == 0).double().mean()
    assert abs(kept - 0.8) < 0.02
    moving = p.accel[p.accel != 0]
    assert moving.min() >= -5 and moving.max() <= 5 and moving.std() > 2
    for k in (STRAIGHT, ARC, SPIRAL):
        assert (p.kind == k).any()
    assert torch.all(p.kappa0[p.kind == STRAIGHT] == 0) and torch.all(
        p.dkappa[p.kind != SPIRAL] == 0
    )
    # Curvature bounded by the lateral-acceleration limit at 10 m/s: 4 / 100.
    assert p.kappa0[:, 0].abs().max() <= 0.04 + 1e-12
    assert p.kappa0[:, 2].abs().max() <= 0.3 + 1e-12  # static agent: the plain bound
    # The last candidate is the constant-velocity line.
    assert torch.all(p.kind[..., -1] == STRAIGHT) and torch.all(p.accel[..., -1] == 0)


def test_straight_lines_have_constant_heading():
    s = TrajectorySampler(num_candidates=3, future=8)
    c = s.rollout(STATE[:, 1:2], params([0, 0, 0], [0.0, 2.0, -1.0], [0.0] * 3, [0.0] * 3))
    x0, y0, yaw0 = STATE[0, 1, :3]
    assert torch.allclose(c[..., 2], yaw0.expand_as(c[..., 2]))
    # Collinear along the heading, and at constant speed exactly v * t ahead.
    lateral = -(c[..., 0] - x0) * math.sin(yaw0) + (c[..., 1] - y0) * math.cos(yaw0)
    assert lateral.abs().max() < 1e-9
    along = (c[0, 0, 0, :, 0] - x0) * math.cos(yaw0) + (c[0, 0, 0, :, 1] - y0) * math.sin(yaw0)
    t = torch.arange(1, 9, dtype=torch.float64) * 0.5
    assert torch.allclose(along, 4.0 * t)
    along_acc = (c[0, 0, 1, :, 0] - x0) * math.cos(yaw0) + (c[0, 0, 1, :, 1] - y0) * math.sin(yaw0)
    assert torch.allclose(along_acc, 4.0 * t + 0.5 * 2.0 * t**2)


@pytest.mark.parametrize("k", [0.05, -0.2])
def test_arcs_have_constant_curvature(k):
    s = TrajectorySampler(num_candidates=2, future=8)
    c = s.rollout(STATE[:, 1:2], params([1, 1], [0.0, 1.5], [k, k], [0.0, 0.0]))[0, 0]
    x0, y0, yaw0 = STATE[0, 1, :3].tolist()
    cx, cy = x0 - math.sin(yaw0) / k, y0 + math.cos(yaw0) / k
    r = torch.hypot(c[..., 0] - cx, c[..., 1] - cy)
    assert (r - 1 / abs(k)).abs().max() < 1e-9
    # Heading change per arc length is k: at constant speed s = v t.
    t = torch.arange(1, 9, dtype=torch.float64) * 0.5
    assert torch.allclose(c[0, :, 2] - yaw0, k * 4.0 * t, atol=1e-9)


def test_spirals_have_curvature_linear_in_arc_length():
    s = TrajectorySampler(num_candidates=1, future=8, substeps=10)
    k0, dk = 0.02, 0.004
    c = s.rollout(STATE[:, 1:2], params([2], [0.0], [k0], [dk]))[0, 0, 0]
    sl = 4.0 * torch.arange(1, 9, dtype=torch.float64) * 0.5
    yaw0 = STATE[0, 1, 2].item()
    assert torch.allclose(c[:, 2] - yaw0, k0 * sl + 0.5 * dk * sl**2, atol=1e-9)
    # Positions: the Fresnel-type integral, against a 50x finer integration.
    fine = TrajectorySampler(num_candidates=1, future=8, substeps=500).rollout(
        STATE[:, 1:2], params([2], [0.0], [k0], [dk])
    )[0, 0, 0]
    assert (c[:, :2] - fine[:, :2]).abs().max() < 1e-3


def test_speed_never_negative_and_braking_stops():
    s = TrajectorySampler(num_candidates=1, future=8)
    c = s.rollout(STATE[:, 1:2], params([0], [-5.0], [0.0], [0.0]))[0, 0, 0]
    x0, y0, yaw0 = STATE[0, 1, :3].tolist()
    along = (c[:, 0] - x0) * math.cos(yaw0) + (c[:, 1] - y0) * math.sin(yaw0)
    assert torch.all(along[1:] - along[:-1] >= -1e-12)
    assert abs(along[-1].item() - 4.0**2 / (2 * 5.0)) < 1e-6  # stops after v^2 / 2a = 1.6 m
    sampled = TrajectorySampler(num_candidates=200).sample(STATE, torch.Generator().manual_seed(1))
    step = sampled[..., 1:, :2] - sampled[..., :-1, :2]
    mid = 0.5 * (sampled[..., 1:, 2] + sampled[..., :-1, 2])
    heading = torch.stack([torch.cos(mid), torch.sin(mid)], -1)
    assert ((step * heading).sum(-1) >= -1e-9).all()  # never drives backwards


def test_pedestrians_are_slow():
    s = TrajectorySampler(
        num_candidates=300, future=8, ped_max_speed=3.0, ped_accel_range=(-1.0, 1.0)
    )
    st = torch.tensor([[[0.0, 0.0, 0.0, 1.4], [0.0, 0.0, 0.0, 1.4]]])
    cls = torch.tensor([[VEHICLE, PEDESTRIAN]])
    p = s.sample_params(st, torch.Generator().manual_seed(0), cls)
    assert p.accel[0, 1].abs().max() <= 1.0 and p.accel[0, 0].abs().max() > 1.0
    c = s.rollout(st, p, cls)
    speed = torch.linalg.vector_norm(c[0, :, :, 1:, :2] - c[0, :, :, :-1, :2], dim=-1) / 0.5
    assert speed[1].max() <= 3.0 + 1e-4 and speed[0].max() > 3.0
    with pytest.raises(ValueError, match="cls"):
        s.sample(st, None, cls[:, :1])


def test_insert_ground_truth_and_U():
    s = TrajectorySampler(num_candidates=50, future=8)
    cand = s.sample(STATE.float(), torch.Generator().manual_seed(0))
    gt = cand[:, :, 7].clone()  # node's candidate 7 becomes the GT ...
    gt[:, :, :, 1] += 0.3  # ... shifted 0.3 m sideways
    gt_valid = torch.tensor([[True, True, False]])
    out, U = insert_ground_truth(cand, gt, gt_valid, threshold=1.0)
    assert out.shape == cand.shape and U.shape == (1, 3, 50) and U.dtype == torch.bool
    assert torch.equal(out[0, :2, 0], gt[0, :2]) and torch.equal(out[0, 2], cand[0, 2])
    assert torch.equal(out[:, :, 1:], cand[:, :, 1:])
    assert U[0, 0, 0] and U[0, 1, 0] and U[0, 0, 7] and U[0, 1, 7]
    assert not U[0, 2].any()
    d = torch.linalg.vector_norm(out[0, :2, :, :, :2] - gt[0, :2, None, :, :2], dim=-1).mean(-1)
    assert torch.equal(U[0, :2], d <= 1.0)
    with pytest.raises(ValueError, match="gt_valid"):
        insert_ground_truth(cand, gt, gt_valid.float())


def test_stratified_draws_one_value_per_stratum():
    K = 16
    s = TrajectorySampler(
        num_candidates=K, accel_range=(-4.0, 4.0), keep_speed_prob=0.0, stratified=True
    )
    state = torch.tensor([[[0.0, 0.0, 0.0, 10.0]] * 3])
    p = s.sample_params(state, torch.Generator().manual_seed(0))
    acc = p.accel[0, :, :-1]  # the last slot is constant velocity
    strata = torch.floor((acc + 4.0) / 8.0 * K).long()
    for row in strata:  # K-1 distinct strata of the K
        assert len(set(row.tolist())) == K - 1


def test_eval_keep_speed_prob_changes_the_actors_in_eval_only():
    s = TrajectorySampler(
        num_candidates=400, eval_keep_speed_prob=0.3, ego={"keep_speed_prob": 0.1}
    )
    st = STATE.expand(8, 3, 4)

    def kept(training: bool) -> torch.Tensor:  # [V]: the share of kept speeds per node
        p = s.sample_params(st, torch.Generator().manual_seed(0), training=training)
        return (p.accel[..., :-1] == 0).double().mean((0, 2))

    assert torch.allclose(kept(True), torch.tensor(0.8, dtype=torch.float64), atol=0.03)
    assert torch.allclose(kept(False), torch.tensor(0.3, dtype=torch.float64), atol=0.03)
    g = lambda: torch.Generator().manual_seed(1)  # noqa: E731
    train, ev = s.sample(st, g()), s.sample(st, g(), training=False)
    assert torch.equal(train[:, 0], ev[:, 0])  # the SDV's own prior, in both modes
    assert not torch.equal(train[:, 1:], ev[:, 1:])
    s.eval_keep_speed_prob = None
    assert torch.equal(s.sample(st, g(), training=False), train)
    with pytest.raises(ValueError, match="eval_keep_speed_prob"):
        TrajectorySampler(num_candidates=4, eval_keep_speed_prob=1.5)


def test_ego_gets_its_own_prior():
    s = TrajectorySampler(
        num_candidates=200,
        accel_range=(-1.0, 1.0),
        keep_speed_prob=0.0,
        kind_probs=(1, 0, 0),
        ego={"accel_range": (2.0, 3.0)},
    )
    state = torch.tensor([[[0.0, 0.0, 0.0, 10.0], [5.0, 0.0, 0.0, 10.0]]])
    cand = s.sample(state, torch.Generator().manual_seed(0))
    x_end = cand[0, :, :-1, -1, 0]
    # 4 s at 10 m/s plus a t^2 / 2 with a in [2, 3] (ego) or [-1, 1] (actor)
    assert (x_end[0] >= 40.0 + 16.0 - 1e-3).all() and (x_end[0] <= 40.0 + 24.0 + 1e-3).all()
    assert (x_end[1] - 5.0 <= 48.0 + 1e-3).all() and (x_end[1] - 5.0 >= 32.0 - 1e-3).all()
    with pytest.raises(ValueError, match="model.sampler.ego"):
        TrajectorySampler(num_candidates=4, ego={"acel_range": (0, 1)})


def _arc_route(radius: float, points: int = 40, spacing: float = 3.0) -> torch.Tensor:
    """[1, P, 2]: a left arc of ``radius`` from the origin, heading +x, a point every spacing."""
    th = torch.arange(points, dtype=torch.float64) * spacing / radius
    return torch.stack([radius * torch.sin(th), radius * (1 - torch.cos(th))], -1)[None]


def test_path_curvature_of_an_arc_a_line_and_a_clamped_end():
    s, k = path_curvature(_arc_route(50.0))
    # chord spacing 2 R sin(3 / 2R): the arc length of point i is i chords
    chord = 2 * 50.0 * math.sin(1.5 / 50.0)
    assert torch.allclose(s[0], chord * torch.arange(1, 39, dtype=torch.float64))
    assert torch.allclose(k, torch.full_like(k, 1 / 50.0), rtol=1e-3)
    line = torch.cat([torch.zeros(10), torch.full((5,), 27.0)])  # a route that ends at x = 27
    route = torch.stack([torch.minimum(torch.arange(15.0) * 3, line.max()), torch.zeros(15)], -1)
    s, k = path_curvature(route[None])
    assert (k == 0).all() and s[0, -1] == 27.0


def test_curvature_at_interpolates_and_is_zero_past_the_table():
    s_tab = torch.tensor([[[3.0, 6.0, 9.0]]])
    k_tab = torch.tensor([[[0.1, 0.2, 0.4]]])
    s = torch.tensor([0.0, 3.0, 4.5, 7.5, 9.0, 9.5]).view(1, 1, 1, -1)
    out = curvature_at(s_tab, k_tab, s)[0, 0, 0]
    assert torch.allclose(out, torch.tensor([0.1, 0.1, 0.15, 0.3, 0.4, 0.0]))


def test_the_ego_follows_its_route_only_with_follow_route():
    kw = dict(num_candidates=32, accel_range=(-2.0, 2.0), max_lat_accel=1.0, stratified=True)
    ego = {"accel_range": (-4.0, 2.0), "keep_speed_prob": 0.1}
    plain = TrajectorySampler(**kw, ego=ego)
    along = TrajectorySampler(**kw, ego={**ego, "follow_route": True})
    assert along.follows_route and not plain.follows_route
    state = torch.tensor([[[0.0, 0.0, 0.0, 15.0], [10.0, 3.0, 0.1, 20.0]]], dtype=torch.float64)
    run = lambda s, route=None: s.sample(state, torch.Generator().manual_seed(0), route=route)  # noqa: E731
    straight = torch.stack([torch.arange(40.0) * 3, torch.zeros(40)], -1)[None].double()
    assert torch.allclose(run(along, straight), run(plain), atol=1e-9)
    curved, ref = run(along, _arc_route(100.0)), run(plain)
    assert torch.equal(curved[:, 1:], ref[:, 1:])  # the actors' candidates do not change
    # the constant-velocity slot (no own curvature) runs on the route's circle
    xy = curved[0, 0, -1, :, :2]
    radius = torch.hypot(xy[:, 0], xy[:, 1] - 100.0)
    assert torch.allclose(radius, torch.full_like(radius, 100.0), atol=1e-3)
    # every candidate keeps its own curvature on top of the route's: its heading at 4 s is its
    # own turn plus (arc length travelled) / R; the arc length from its plain polyline
    pts = torch.cat([torch.zeros(32, 1, 2, dtype=torch.float64), ref[0, 0, :, :, :2]], 1)
    travelled = (pts[:, 1:] - pts[:, :-1]).norm(dim=-1).sum(-1)
    turn = curved[0, 0, :, -1, 2] - ref[0, 0, :, -1, 2]
    assert torch.allclose(turn, travelled / 100.0, atol=2e-3)
    with pytest.raises(ValueError, match="follow_route"):
        along.sample(state, torch.Generator().manual_seed(0))
