"""Energies: E_a samples F_b where it should, E_s against a loop-by-loop reference, E_g geometry."""

import math

import pytest
import torch

from inmp import PEDESTRIAN, VEHICLE
from inmp.core.grid import BevGrid
from inmp.model.energy import (
    SafetyEnergy,
    UnaryEnergy,
    footprint_circles,
    sample_bev,
)
from inmp.model.goal import GoalEnergy, goal_energy
from inmp.model.sampler import TrajectorySampler

GRID = BevGrid(-20.0, 20.0, -10.0, 10.0, 0.5)  # 80 x 40, deliberately not square
VEH = [1.8, 4.5]


def straight(x0, y0, v, F=8, dt=0.5, yaw=0.0):
    """[F, 3] constant-velocity line."""
    t = torch.arange(1, F + 1, dtype=torch.float64) * dt
    return torch.stack(
        [x0 + v * t * math.cos(yaw), y0 + v * t * math.sin(yaw), torch.full_like(t, yaw)], -1
    )


def test_sample_bev_reads_the_cell_under_each_point():
    xs, ys = GRID.cell_centres()
    F_b = torch.stack(
        [
            torch.tensor(xs)[:, None].expand(GRID.nx, GRID.ny),
            torch.tensor(ys)[None].expand(GRID.nx, GRID.ny),
        ]
    )[None].float()
    pts = torch.tensor([[[3.3, -2.1], [-15.0, 7.7], [0.0, 0.0]]])
    out = sample_bev(F_b, GRID, pts)
    assert out.shape == (1, 3, 2)
    torch.testing.assert_close(out, pts)  # a linear field is reproduced by bilinear sampling
    assert torch.all(sample_bev(F_b, GRID, torch.tensor([[[30.0, 0.0], [0.0, -15.0]]])) == 0)


def test_unary_energy_shape_and_locality():
    torch.manual_seed(0)
    net = UnaryEnergy(4, GRID, F=8, hidden=16)
    cand = torch.stack([straight(0, 0, 1.0), straight(-15, -5, 0.5)])[
        None, :, None
    ].float()  # [1, 2, 1, 8, 3]
    cand = cand.expand(2, 2, 3, 8, 3).contiguous()
    F_b = torch.randn(2, 4, GRID.nx, GRID.ny)
    state = torch.tensor([[0.0, 0.0, 0.0, 2.0], [-15.0, -5.0, 0.0, 1.0]]).expand(2, 2, 4)
    e = net(F_b, cand, state)
    assert e.shape == (2, 2, 3)
    F2 = F_b.clone()
    F2[:, :, : GRID.nx // 4] += 5.0  # x < -10 m: under node 1's path only
    e2 = net(F2, cand, state)
    assert torch.allclose(e2[:, 0], e[:, 0]) and (e2[:, 1] - e[:, 1]).abs().min() > 1e-4
    F_b.requires_grad_(True)
    net(F_b, cand, state).sum().backward()
    assert F_b.grad.abs().sum() > 0 and all(p.grad is not None for p in net.parameters())
    with pytest.raises(ValueError, match="UnaryEnergy"):
        net(F_b[:, :3], cand, state)
    with pytest.raises(ValueError, match="node state"):
        net(F_b, cand)


def test_unary_scene_context_sees_the_map_off_the_path():
    """With context > 0, F_b far from every candidate changes E_a (the pooled scene vector);
    context 0 is blind to it, and the context vector is the mean of F_b over each pooled cell."""
    torch.manual_seed(0)
    cand = straight(0, 0, 1.0)[None, None, None].float().expand(1, 1, 2, 8, 3).contiguous()
    state = torch.tensor([[[0.0, 0.0, 0.0, 2.0]]])
    F_b = torch.randn(1, 4, GRID.nx, GRID.ny)
    F2 = F_b.clone()
    F2[:, :, :10, :10] += 3.0  # x < -15 m, y < -5 m: no candidate comes near
    plain = UnaryEnergy(4, GRID, F=8, hidden=16)
    assert torch.equal(plain(F_b, cand, state), plain(F2, cand, state))
    net = UnaryEnergy(4, GRID, F=8, hidden=16, context=8, context_pool=2)
    assert (net(F_b, cand, state) - net(F2, cand, state)).abs().max() > 1e-4
    pooled = net.context[1](net.context[0](F_b))  # [1, 4 * 2 * 2]
    ref = F_b[0, :, : GRID.nx // 2, : GRID.ny // 2].mean((-1, -2))  # cell (0, 0) per channel
    torch.testing.assert_close(pooled.view(4, 2, 2)[:, 0, 0], ref)
    with pytest.raises(ValueError, match="model.unary.context"):
        UnaryEnergy(4, GRID, F=8, context=-1)


def test_unary_kinematic_features_in_the_node_frame():
    """An actor heading +90 deg at 2 m/s whose candidate runs 1 m/s faster and drifts 1 m left
    of its heading: lead over CV = t m, lateral = +1 m, heading change 0."""
    net = UnaryEnergy(4, GRID, F=8, hidden=16)
    t = torch.arange(1, 9) * 0.5
    x0, y0 = 3.0, -2.0
    cand = torch.stack([x0 - torch.ones(8), y0 + 3.0 * t, torch.full((8,), math.pi / 2)], -1)
    state = torch.tensor([[[x0, y0, math.pi / 2, 2.0]]])
    kin, speed = net._kinematic(cand[None, None, None], state)
    assert torch.allclose(kin[0, 0, 0, :, 0], t / 5.0, atol=1e-5)
    assert torch.allclose(kin[0, 0, 0, :, 1], torch.full((8,), 1.0 / 2.0), atol=1e-5)
    assert torch.allclose(kin[0, 0, 0, :, 2], torch.zeros(8), atol=1e-5)
    assert torch.allclose(speed, torch.tensor(0.1))


def test_footprint_circles_cover_the_box():
    traj = straight(0, 0, 0.0, F=1)[None, None, None]  # [1, 1, 1, 1, 3] at the origin, yaw 0
    cen, r = footprint_circles(
        traj.expand(1, 2, 1, 1, 3),
        torch.tensor([[VEH, [0.6, 0.6]]]),
        torch.tensor([[VEHICLE, PEDESTRIAN]]),
        3,
    )
    torch.testing.assert_close(
        cen[0, 0, 0, 0, :, 0], torch.tensor([-1.5, 0.0, 1.5], dtype=torch.float64)
    )
    assert torch.all(cen[0, 1] == 0)
    assert abs(r[0, 1].item() - math.hypot(0.3, 0.3)) < 1e-6
    # Every corner of the vehicle box lies inside some circle.
    for cx, cy in [(2.25, 0.9), (-2.25, -0.9), (0.75, 0.9)]:
        d = torch.hypot(cen[0, 0, 0, 0, :, 0] - cx, cen[0, 0, 0, 0, :, 1] - cy)
        assert d.min() <= r[0, 0] + 1e-6


def reference_terms(cand, size, valid, cls, d_safe, n, dt, d_lat=None, d_lon=None, d_act=None):
    """Loop-by-loop E_s terms (collision, speed-weighted squared violation); d_lat / d_lon: the
    SDV's margins across / along its heading (d(phi) of SafetyEnergy), d_act the actors' (None:
    d_safe)."""
    B, V, K, F, _ = cand.shape
    cen, rad = footprint_circles(cand, size, cls, n)
    coll = torch.zeros(B, V, V, K, K, dtype=cand.dtype)
    viol = torch.zeros_like(coll)
    for b in range(B):
        for i in range(V):
            for j in range(V):
                if i == j or not (valid[b, i] and valid[b, j]):
                    continue
                for a in range(K):
                    for c in range(K):
                        for f in range(F):
                            d = min(
                                math.dist(cen[b, i, a, f, p].tolist(), cen[b, j, c, f, q].tolist())
                                for p in range(n)
                                for q in range(n)
                            )
                            clr = d - rad[b, i].item() - rad[b, j].item()
                            coll[b, i, j, a, c] = max(coll[b, i, j, a, c].item(), float(clr < 0))
                            m = d_safe if d_act is None else d_act
                            if 0 in (i, j):
                                lat = d_safe if d_lat is None else d_lat
                                lon = lat if d_lon is None else d_lon
                                e, o = (cand[b, i, a, f], cand[b, j, c, f])[:: 1 if i == 0 else -1]
                                dx, dy = (o[:2] - e[:2]).tolist()
                                cos = dx * math.cos(e[2]) + dy * math.sin(e[2])
                                m = lat + (lon - lat) * (cos / math.hypot(dx, dy)) ** 2
                            if 0 in (i, j):
                                ego = cand[b, 0, a if i == 0 else c]
                                g = max(f, 1)
                                s = math.dist(ego[g, :2].tolist(), ego[g - 1, :2].tolist()) / dt
                            else:
                                s = 1.0
                            viol[b, i, j, a, c] += s * max(0.0, m - clr) ** 2
    return coll, viol


def test_safety_terms_match_reference():
    g = torch.Generator().manual_seed(0)
    state = torch.tensor(
        [[[0.0, 0.0, 0.0, 8.0], [6.0, 2.5, 0.3, 6.0], [3.0, -3.0, 2.0, 1.0], [0, 0, 0, 0]]],
        dtype=torch.float64,
    )
    cand = TrajectorySampler(num_candidates=3, future=4).sample(state, g)
    size = torch.tensor([[VEH, VEH, [0.6, 0.6], VEH]], dtype=torch.float64)
    cls = torch.tensor([[VEHICLE, VEHICLE, PEDESTRIAN, VEHICLE]])
    valid = torch.tensor([[True, True, True, False]])
    E = SafetyEnergy(d_safe=2.0)
    coll, viol = E.terms(cand, size, valid, cls)
    rc, rv = reference_terms(cand, size, valid, cls, 2.0, 3, 0.5)
    torch.testing.assert_close(coll, rc)
    torch.testing.assert_close(viol, rv)
    assert coll.sum() > 0 and viol.sum() > 0  # the scene does interact
    # Chunking changes nothing.
    small = SafetyEnergy(d_safe=2.0, max_elems=1)
    torch.testing.assert_close(small.terms(cand, size, valid, cls)[1], viol)
    e = E(cand, size, valid, cls)
    torch.testing.assert_close(e, e.transpose(1, 2).transpose(-1, -2))
    assert torch.all(e[:, 3] == 0) and torch.all(e[:, :, 3] == 0)
    # the eval-mode margins (the SDV's across below d_safe, along above it), against the loops:
    # the pairs of actors keep d_safe unless eval_d_actors says otherwise
    lon = SafetyEnergy(d_safe=2.0, eval_d_safe=1.0, eval_d_lon=3.5).eval()
    coll, viol = lon.terms(cand, size, valid, cls)
    rc, rv = reference_terms(cand, size, valid, cls, 2.0, 3, 0.5, d_lat=1.0, d_lon=3.5)
    torch.testing.assert_close(coll, rc)
    torch.testing.assert_close(viol, rv)
    base = E.terms(cand, size, valid, cls)[1]
    torch.testing.assert_close(viol[:, 1:, 1:], base[:, 1:, 1:])
    assert (viol[:, 0] != base[:, 0]).any()
    lon.set_eval_margin(eval_d_actors=3.0)
    rv = reference_terms(cand, size, valid, cls, 2.0, 3, 0.5, d_lat=1.0, d_lon=3.5, d_act=3.0)[1]
    torch.testing.assert_close(lon.terms(cand, size, valid, cls)[1], rv)


def pair_energy(gap, ego_speed=10.0, d_safe=2.0, other_x=0.0):
    """Ego and one car side by side (lateral centre distance ``gap``), same speed."""
    cand = torch.stack([straight(0, 0, ego_speed), straight(other_x, gap, ego_speed)])[
        None, :, None
    ]
    E = SafetyEnergy(d_safe=d_safe, w_collision=1.0, w_distance=1.0)
    size = torch.tensor([[VEH, VEH]], dtype=torch.float64)
    return E.terms(cand, size, torch.ones(1, 2, dtype=torch.bool))


def test_collision_indicator_and_safety_distance():
    c, v = pair_energy(gap=1.0)
    assert c[0, 0, 1, 0, 0] == 1
    c, v = pair_energy(gap=30.0)
    assert c[0, 0, 1, 0, 0] == 0 and v[0, 0, 1, 0, 0] == 0
    r = math.hypot(4.5 / 6, 0.9)  # circle radius of a 1.8 x 4.5 car
    gaps = [2 * r + 1.5, 2 * r + 1.0, 2 * r + 0.5]  # no collision, inside d_safe = 2 m
    vs = [pair_energy(gap)[1][0, 0, 1, 0, 0].item() for gap in gaps]
    assert all(pair_energy(gap)[0][0, 0, 1, 0, 0] == 0 for gap in gaps)
    assert 0 < vs[0] < vs[1] < vs[2]
    # Squared violation, summed over 8 steps, scaled by the ego speed 10 m/s.
    assert abs(vs[1] - 8 * 10.0 * 1.0**2) < 1e-6
    slow = pair_energy(gaps[1], ego_speed=5.0)[1][0, 0, 1, 0, 0].item()
    assert abs(slow - vs[1] / 2) < 1e-6


def test_eval_margins_apply_in_eval_mode_only():
    r = math.hypot(4.5 / 6, 0.9)
    size, valid = (
        torch.tensor([[VEH, VEH]], dtype=torch.float64),
        torch.ones(1, 2, dtype=torch.bool),
    )

    def viol(E, x, y):  # the SDV at the origin heading +x, the other car's centre at (x, y)
        cand = torch.stack([straight(0, 0, 10.0), straight(x, y, 10.0)])[None, :, None]
        return E.terms(cand, size, valid)[1][0, 0, 1, 0, 0].item()

    beside = (0.0, 2 * r + 1.5)  # clearance 1.5 m across
    ahead = (3.0 + 2 * r + 1.5, 0.0)  # clearance 1.5 m along (circle centres +-1.5 m)
    E = SafetyEnergy(d_safe=1.0, eval_d_safe=2.0)
    assert E.eval().margin == (2.0, 2.0, 1.0) and E.train().margin == (1.0, 1.0, 1.0)
    assert viol(E, *beside) == 0 and viol(E, *ahead) == 0  # outside d_safe 1 in training
    E.eval()
    assert abs(viol(E, *beside) - 8 * 10.0 * 0.5**2) < 1e-6  # 8 steps, ego speed 10 m/s
    assert abs(viol(E, *ahead) - 8 * 10.0 * 0.5**2) < 1e-6
    # along the heading only: 3 m ahead, d_safe 1 beside
    E = SafetyEnergy(d_safe=1.0, eval_d_lon=3.0).eval()
    assert E.margin == (1.0, 3.0, 1.0)
    assert viol(E, *beside) == 0
    assert abs(viol(E, *ahead) - 8 * 10.0 * 1.5**2) < 1e-6
    E.set_eval_margin(eval_d_safe=1.2)  # None leaves the other one as it is
    assert E.margin == (1.2, 3.0, 1.0)
    # two actors side by side, 1.5 m apart, far from the SDV: only eval_d_actors reaches them
    cand = torch.stack(
        [straight(0, 0, 10.0), straight(0, 30.0, 10.0), straight(0, 30.0 + 2 * r + 1.5, 10.0)]
    )[None, :, None]
    size3, valid3 = (
        torch.tensor([[VEH] * 3], dtype=torch.float64),
        torch.ones(1, 3, dtype=torch.bool),
    )
    assert E.terms(cand, size3, valid3)[1].sum() == 0
    E.set_eval_margin(eval_d_actors=2.0)
    viol = E.terms(cand, size3, valid3)[1]
    assert abs(viol[0, 1, 2, 0, 0].item() - 8 * 0.5**2) < 1e-6 and viol[0, 0].sum() == 0
    with pytest.raises(ValueError, match="eval_d_lon"):
        E.set_eval_margin(eval_d_lon=-1.0)


def test_safety_weights_are_learnable():
    cand = torch.stack([straight(0, 0, 10.0), straight(0, 1.0, 10.0), straight(0, 3.0, 10.0)])[
        None, :, None
    ]
    E = SafetyEnergy(w_collision=2.0, w_distance=0.5)
    assert abs(E.w_c.item() - 2.0) < 1e-6 and abs(E.w_d.item() - 0.5) < 1e-6
    out = E(
        cand,
        torch.tensor([[VEH, VEH, VEH]], dtype=torch.float64),
        torch.ones(1, 3, dtype=torch.bool),
    )
    out.sum().backward()
    assert E.raw_w_c.grad > 0 and E.raw_w_d.grad > 0


def test_goal_energy_geometry():
    route = torch.tensor([[[0.0, 0.0], [20.0, 0.0], [40.0, 0.0]]], dtype=torch.float64)
    cand = torch.stack([straight(0, y, 4.0) for y in (0.0, 1.0, -2.5)])[None]  # [1, 3, 8, 3]
    e = goal_energy(cand, route)
    torch.testing.assert_close(e, torch.tensor([[0.0, 1.0, 2.5]], dtype=torch.float64))
    # A bent route: a point on its second leg is 0 away; past the end, the distance to the end.
    bent = torch.tensor([[[0.0, 0.0], [10.0, 0.0], [10.0, 10.0]]], dtype=torch.float64)
    pts = torch.tensor([[[[10.0, 5.0, 0.0], [10.0, 13.0, 0.0]]]], dtype=torch.float64)
    torch.testing.assert_close(goal_energy(pts, bent), torch.tensor([[1.5]], dtype=torch.float64))
    # Padding: invalid trailing points are ignored; a single valid point is a point.
    padded = torch.tensor(
        [[[0.0, 0.0], [20.0, 0.0], [0.0, 50.0], [0.0, 50.0]]], dtype=torch.float64
    )
    ok = torch.tensor([[True, True, False, False]])
    torch.testing.assert_close(goal_energy(cand, padded, ok), e)
    one = torch.tensor([[True, False, False, False]])
    pt = torch.tensor([[[[3.0, 4.0, 0.0]]]], dtype=torch.float64)
    torch.testing.assert_close(
        goal_energy(pt, padded, one), torch.tensor([[5.0]], dtype=torch.float64)
    )
    assert goal_energy(pt, padded, torch.zeros_like(one)).item() == 0
    scaled = GoalEnergy(w_goal=3.0)(cand, route)
    torch.testing.assert_close(scaled, 3.0 * e, rtol=1e-5, atol=1e-6)
    with pytest.raises(ValueError, match="route"):
        goal_energy(cand, route[0])


def test_goal_energy_of_a_route_of_lanes_takes_each_waypoint_to_its_nearest_lane():
    # Two lanes: y = 0 for x in [0, 30] (the ramp, which ends) and y = 4 for x in [10, 60].
    ramp = torch.stack([torch.linspace(0, 30, 4), torch.zeros(4)], -1)
    main = torch.stack([torch.linspace(10, 60, 4), torch.full((4,), 4.0)], -1)
    lanes = torch.stack([ramp, main])[None].double()  # [1, R=2, P=4, 2]
    # a candidate that stays on the ramp, one that changes lanes at x 15-20, one beyond the end
    stay = [[x, 0.0, 0.0] for x in (5.0, 10.0, 15.0, 20.0)]
    change = [[5.0, 0.0, 0.0], [10.0, 1.0, 0.0], [15.0, 3.0, 0.0], [20.0, 4.0, 0.0]]
    beyond = [[30.0, 0.0, 0.0], [35.0, 0.0, 0.0], [40.0, 0.0, 0.0], [45.0, 0.0, 0.0]]
    cand = torch.tensor([[stay, change, beyond]], dtype=torch.float64)  # [1, 3, 4, 3]
    got = goal_energy(cand, lanes)
    # brute force: each waypoint's distance to each lane by dense sampling, min over lanes
    dense = [
        torch.stack([torch.linspace(0, 30, 3001), torch.zeros(3001)], -1),
        torch.stack([torch.linspace(10, 60, 5001), torch.full((5001,), 4.0)], -1),
    ]
    pts = cand[0, ..., :2].float()
    d = torch.stack([torch.cdist(pts.reshape(-1, 2), ln).amin(-1) for ln in dense]).amin(0)
    torch.testing.assert_close(got[0].float(), d.view(3, 4).mean(-1), atol=2e-3, rtol=0)
    # by hand: change is 0, 1 (ramp), 1 (main), 0 away; beyond is 0 (the ramp's end), 4, 4, 4
    torch.testing.assert_close(got, torch.tensor([[0.0, 0.5, 3.0]], dtype=torch.float64))
    # one lane given as [B, 1, P, 2] equals the polyline form; an all-invalid lane is no lane
    torch.testing.assert_close(goal_energy(cand, lanes[:, :1]), goal_energy(cand, lanes[:, 0]))
    none = torch.tensor([[[True] * 4, [False] * 4]])
    torch.testing.assert_close(goal_energy(cand, lanes, none), goal_energy(cand, lanes[:, 0]))


def test_dead_end_cost_grows_toward_the_end_of_a_lane_that_ends():
    # the ramp y = 0, x in [0, 30] ends; the main lane y = 4, x in [10, 60] goes on
    ramp = torch.stack([torch.linspace(0, 30, 4), torch.zeros(4)], -1)
    main = torch.stack([torch.linspace(10, 60, 6), torch.full((6,), 4.0)], -1)
    main = main[[0, 1, 2, 3, 4, 5, 5]]  # padded with its last point: still 50 m long
    ramp = ramp[[0, 1, 2, 3, 3, 3, 3]]
    lanes = torch.stack([ramp, main])[None].double()  # [1, 2, 7, 2]
    xy = [(5.0, 0.0), (20.0, 0.0), (25.0, 0.0), (28.0, 0.0), (30.0, 0.0), (20.0, 3.0), (40, 4.0)]
    cand = torch.tensor([[[[x, y, 0.0]] for x, y in xy]], dtype=torch.float64)  # [1, 7, 1, 3]
    got = goal_energy(cand, lanes, dead_end=(20.0, 4.0))
    # by hand: the ramp's last 20 m (x 10-30) add 4 * (x - 10) / 20; the main lane is 4 m away
    want = torch.tensor([[0.0, 2.0, 3.0, 3.6, 4.0, 1.0, 0.0]], dtype=torch.float64)
    torch.testing.assert_close(got, want)
    torch.testing.assert_close(
        goal_energy(cand, lanes, dead_end=(20.0, 0.0)), goal_energy(cand, lanes)
    )
    # lanes of one length (no dead end) and one polyline: the paper's E_g whatever (L, c)
    same = torch.stack([ramp, ramp + torch.tensor([0.0, 4.0])])[None].double()
    torch.testing.assert_close(
        goal_energy(cand, same, dead_end=(20.0, 4.0)), goal_energy(cand, same)
    )
    torch.testing.assert_close(
        goal_energy(cand, lanes[:, 0], dead_end=(20.0, 4.0)), goal_energy(cand, lanes[:, 0])
    )
    E_g = GoalEnergy(w_goal=1.0, eval_weight=2.0, dead_end_length=20.0, dead_end_cost=4.0)
    torch.testing.assert_close(E_g.eval()(cand, lanes), 2.0 * want)
    E_g.set_dead_end(cost=0.0)
    torch.testing.assert_close(E_g.eval()(cand, lanes), 2.0 * goal_energy(cand, lanes))
    assert E_g.dead_end == (20.0, 0.0)
    with pytest.raises(ValueError, match="dead_end_length"):
        E_g.set_dead_end(length=0.0)
    with pytest.raises(ValueError, match="dead_end_cost"):
        GoalEnergy(dead_end_cost=-1.0)


def test_goal_weight_is_learned_in_training_and_fixed_in_eval():
    cand = torch.tensor([[[[0.0, 1.0, 0.0]] * 3, [[0.0, 3.0, 0.0]] * 3]])  # [B=1, K=2, F=3, 3]
    route = torch.stack([torch.linspace(-5, 20, 26), torch.zeros(26)], -1)[None]
    base = goal_energy(cand, route)
    E_g = GoalEnergy(w_goal=1.0, eval_weight=10.0)
    torch.testing.assert_close(E_g.train()(cand, route), base, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(E_g.eval()(cand, route), 10.0 * base)
    E_g.set_weight(None)  # e.g. the frozen teacher in distillation
    torch.testing.assert_close(E_g.eval()(cand, route), base, rtol=1e-5, atol=1e-6)
    E_g.set_weight(3.0)
    torch.testing.assert_close(E_g.eval()(cand, route), 3.0 * base)
    assert torch.allclose(torch.nn.functional.softplus(E_g.raw_w_g), torch.tensor(1.0))
    assert base[0, 1] > base[0, 0] > 0  # 3 m off the route costs more than 1 m


def test_progress_reward_pays_per_metre_ahead_in_eval_mode_only():
    """w_p * x_F off E_g: a candidate that stops (last waypoint 2 m ahead) against one that
    drives on (30 m ahead), both on the route."""
    x = torch.tensor([[0.0, 1.0, 2.0], [0.0, 15.0, 30.0]])
    cand = torch.stack([x, torch.zeros_like(x), torch.zeros_like(x)], -1)[None]  # [1, 2, 3, 3]
    route = torch.stack([torch.linspace(-5, 40, 46), torch.zeros(46)], -1)[None]
    E_g = GoalEnergy(w_goal=1.0, eval_weight=3.0, eval_progress_weight=0.1)
    torch.testing.assert_close(E_g.eval()(cand, route), torch.tensor([[-0.2, -3.0]]))
    torch.testing.assert_close(E_g.train()(cand, route), torch.zeros(1, 2))
    E_g.set_progress(0.0)
    torch.testing.assert_close(E_g.eval()(cand, route), torch.zeros(1, 2))
    with pytest.raises(ValueError, match="eval_progress_weight"):
        E_g.set_progress(-0.1)
