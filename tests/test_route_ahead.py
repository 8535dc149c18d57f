"""E_m, the learned energy of the SDV's candidates given the route ahead (inmp.model.route_ahead)
and its pretraining prototype (benchmarks/bench_route_prior.py)."""

from __future__ import annotations

import sys
from pathlib import Path
from types import SimpleNamespace

import pytest
import torch

sys.path.insert(0, str(Path(__file__).parents[1] / "benchmarks"))
import bench_route_prior as bench  # noqa: E402
from inmp import PEDESTRIAN, VEHICLE  # noqa: E402
from inmp.jobs import sdv_fit  # noqa: E402
from inmp.jobs.config import group_config  # noqa: E402
from inmp.jobs.schema import build_net  # noqa: E402
from inmp.model.ego_history import EgoHistoryEnergy  # noqa: E402
from inmp.model.route_ahead import (  # noqa: E402
    CLIP,
    RouteAheadEnergy,
    gap_features,
    route_features,
    stream_features,
)
from tests.helpers.student_terms import (  # noqa: E402
    assert_adds_to_the_sdv_unary_only,
    assert_student_only,
    ranks_after_training,
)
from tests.test_inmp_net import PLANNER, _batch  # noqa: E402

F, DT = 4, 0.5


def _lane(y: float, x_end: float, P: int = 41) -> torch.Tensor:
    """A straight lane along x at height y from x = 0 to x_end, P points (the last repeated
    where it ends early, as the world pads a lane that ends)."""
    x = torch.linspace(0.0, 120.0, P).clamp(max=x_end)
    return torch.stack([x, torch.full_like(x, y)], -1)


def _merge_route() -> torch.Tensor:
    """[1, 2, P, 2]: a main lane at y = 4 m that goes on for 120 m, a ramp at y = 0 that ends at
    x = 60 m."""
    return torch.stack([_lane(4.0, 120.0), _lane(0.0, 60.0)])[None]


def test_route_features_by_hand():
    pts = torch.tensor([[[10.0, 0.0], [30.0, 3.0], [70.0, 1.0]]])
    rho = route_features(pts, _merge_route(), lat_scale=2.0, length_scale=50.0)
    # (10, 0) on the ramp: 0 m from the nearest lane, 4 m from the main lane, 50 m of ramp left;
    # (30, 3): 1 m from the main lane, 3 m from the ramp, 30 m of it left; (70, 1): past the
    # ramp's end (the projection is the end itself: 0 m left), 3 m from the main lane
    want = torch.tensor([[[0.0, 2.0, 1.0], [0.5, 0.5, 0.6], [1.5, 1.5, 0.0]]])
    assert torch.allclose(rho, want, atol=1e-5)


def test_route_features_without_a_dead_end_and_far_from_the_road():
    lanes = torch.stack([_lane(4.0, 120.0), _lane(0.0, 120.0)])[None]
    pts = torch.tensor([[[10.0, 1.0], [10.0, -40.0]]])
    rho = route_features(pts, lanes, lat_scale=2.0, length_scale=50.0)
    # no lane ends in view: the remaining length reads CLIP; 40 m off road clips at CLIP too
    assert torch.allclose(rho, torch.tensor([[[0.5, 0.5, CLIP], [CLIP, CLIP, CLIP]]]))
    one = route_features(pts, lanes[:, 1], lat_scale=2.0, length_scale=50.0)
    assert torch.allclose(one[0, 0], torch.tensor([0.5, 0.5, CLIP]))


def test_stream_features_by_hand():
    # x, y, yaw, speed: two vehicles in the main lane (y = 4), one on the ramp, a pedestrian in
    # the main lane, a vehicle beyond STREAM_REACH and an empty slot
    rows = [[10, 4, 0, 12], [-20, 4.5, 0, 8], [5, 0, 0, 20], [0, 4, 0, 1], [50, 4, 0, 30]]
    state = torch.tensor([rows + [[0, 4, 0, 9]]]).float()
    valid = torch.tensor([[True, True, True, True, True, False]])
    cls = torch.tensor([[VEHICLE, VEHICLE, VEHICLE, PEDESTRIAN, VEHICLE, VEHICLE]])
    got = stream_features(_merge_route(), state, valid, cls, torch.tensor([6.0]), 20.0)
    # mean speed (12 + 8) / 2 = 10 against v0 6: 0.2; 2 of them: 0.5; the nearest at x = 10: 0.5
    assert torch.allclose(got, torch.tensor([[0.2, 0.5, 0.5]]))
    none = stream_features(_merge_route(), state, valid & False, cls, torch.tensor([6.0]), 20.0)
    assert torch.equal(none, torch.tensor([[0.0, 0.0, CLIP]]))
    em = RouteAheadEnergy(F, DT, hidden=4, stream=True)
    with pytest.raises(ValueError, match="route_ahead.stream / gaps need the actor nodes"):
        em(torch.zeros(1, 2, F, 3), _merge_route(), torch.ones(1))
    E = em(torch.zeros(1, 2, F, 3), _merge_route(), torch.ones(1), (state, valid, cls))
    assert E.shape == (1, 2)


def test_gap_features_by_hand():
    # a leader at x = 10 (12 m/s), a follower at x = -20 (8 m/s), a nearer car off the stream
    # (on the ramp) and one beyond STREAM_REACH, which neither counts; F = 4 steps of 0.5 s
    rows = [[10, 4, 0, 12], [-20, 4.5, 0, 8], [5, 0, 0, 20], [-50, 4, 0, 30]]
    state = torch.tensor([rows]).float()
    valid, cls = torch.ones(1, 4, dtype=torch.bool), torch.full((1, 4), VEHICLE)
    t = torch.arange(1, F + 1) * DT
    stop = torch.zeros(F, 3)
    go = torch.stack([16 * t, torch.zeros_like(t), torch.zeros_like(t)], -1)
    got = gap_features(_merge_route(), state, valid, cls, torch.stack([stop, go])[None], t)
    assert got.shape == (1, 2, 2 * F)
    lead_f = torch.stack([(10 + 12 * t) - 0, (10 + 12 * t) - 16 * t]) / 20
    lead_r = torch.stack([0 - (-20 + 8 * t), 16 * t - (-20 + 8 * t)]) / 20
    assert torch.allclose(got[0], torch.cat([lead_f, lead_r], -1), atol=1e-6)
    # no stream: CLIP; a leader that moves away at its heading's speed only (yaw pi / 2: 0 m/s)
    empty = gap_features(_merge_route(), state, valid & False, cls, stop[None, None], t)
    assert torch.equal(empty, torch.full((1, 1, 2 * F), CLIP))
    side = state.clone()
    side[0, 0, 2] = torch.pi / 2
    lead = gap_features(_merge_route(), side, valid, cls, stop[None, None], t)[0, 0, :F]
    assert torch.allclose(lead, torch.full((F,), 0.5), atol=1e-5)
    em = RouteAheadEnergy(F, DT, hidden=4, gaps=True)
    x = em.inputs(torch.stack([stop, go])[None], _merge_route(), torch.ones(1), (state, valid, cls))
    assert x.shape == (1, 2, 6 * F + 4 + 2 * F)
    assert torch.equal(x[..., 6 * F : 8 * F], got)


def test_e_m_starts_at_zero_and_learns_to_rank_by_where_the_ramp_ends():
    """Two scenes that differ only in the ramp's end: E_m alone, trained with L_P through LBP,
    learns to pick the candidate that merges (ramp ends soon) or keeps its lane (it does not)."""
    t = torch.arange(1, F + 1) * DT
    keep = torch.stack([10 * t, torch.zeros_like(t), torch.zeros_like(t)], -1)
    merge = torch.stack([10 * t, 4 * t / t[-1], torch.zeros_like(t)], -1)
    cand = torch.stack([keep, merge])[None].expand(2, -1, -1, -1)  # [2, 2, F, 3]
    route = torch.cat([_merge_route(), torch.stack([_lane(4.0, 120.0), _lane(0.0, 120.0)])[None]])
    speed = torch.tensor([10.0, 10.0])
    torch.manual_seed(0)
    em = RouteAheadEnergy(F, DT, hidden=16)
    assert torch.equal(em(cand, route, speed), torch.zeros(2, 2))
    target = torch.tensor([[1], [0]])
    marg = ranks_after_training(lambda: em(cand, route, speed), em.parameters(), target)
    assert marg[0, 0, 1] > 0.9 and marg[1, 0, 0] > 0.9


def test_a_tiny_net_adds_e_m_to_the_sdv_unary_only():
    assert_adds_to_the_sdv_unary_only(
        "route_ahead", "E_m", lambda net, out, b: net.E_m(out.cand[:, 0], b.route, b.ego_speed)
    )


def test_e_m_is_the_students_alone_and_a_bad_config_names_the_field(tmp_path):
    assert_student_only(tmp_path, "route_ahead")
    with pytest.raises(ValueError, match="RouteAheadEnergy: built for F = 4"):
        RouteAheadEnergy(F, DT, hidden=4)(torch.zeros(1, 2, 3, 3), _merge_route(), torch.ones(1))


def test_the_prototype_attaches_its_fitted_terms_scaled_to_a_checkpoint(tmp_path):
    """bench_route_prior attach: the checkpoint's net then carries E_m and E_h (speed history)
    whose energies are lambda x the fitted ones, and nothing else of it changes."""
    cfg = group_config("model", "tiny", {})
    torch.manual_seed(0)
    net = build_net(cfg, PLANNER).eval()
    sd = {f"net.{k}": v for k, v in net.state_dict().items()}
    torch.save({"state_dict": sd, "hyper_parameters": {"cfg": {"model": cfg}}}, tmp_path / "a.ckpt")
    F, dt, T = net.sampler.F, net.sampler.dt, cfg["bev"]["num_past"]
    terms = {"E_m": RouteAheadEnergy(F, dt, hidden=8), "E_h": EgoHistoryEnergy(F, T, dt, 8)}
    for t in terms.values():
        torch.nn.init.normal_(t.mlp[-1].weight)
    prior = {
        "terms": {k: t.state_dict() for k, t in terms.items()},
        "hp": {"hidden": 8, "history": True},
    }
    torch.save(prior, tmp_path / "p.pt")
    args = SimpleNamespace(
        ckpt=str(tmp_path / "a.ckpt"),
        prior=str(tmp_path / "p.pt"),
        out=str(tmp_path / "b.ckpt"),
        scale=0.5,
    )
    bench.attach(args)
    ck = torch.load(tmp_path / "b.ckpt", weights_only=False)
    model = ck["hyper_parameters"]["cfg"]["model"]
    assert model["route_ahead"]["hidden"] == 8 and model["ego_history"]["lateral"] is False
    net_b = build_net(model, PLANNER).eval()
    net_b.load_state_dict({k.removeprefix("net."): v for k, v in ck["state_dict"].items()})
    batch = _batch(cfg)
    cand = net.sampler.sample(net.gt_actor_nodes(batch).state, torch.Generator().manual_seed(0))[
        :, 0
    ]
    with torch.no_grad():
        want = terms["E_m"](cand, batch.route, batch.ego_speed)
        assert torch.allclose(net_b.E_m(cand, batch.route, batch.ego_speed), 0.5 * want, atol=1e-5)
        assert want.abs().max() > 0
        terms["E_h"].keep[1:] = 0.0  # attach keeps the speed history only
        want_h = terms["E_h"](cand, batch.ego_past, batch.ego_speed)
        assert torch.allclose(
            net_b.E_h(cand, batch.ego_past, batch.ego_speed), 0.5 * want_h, atol=1e-5
        )
    for k, v in sd.items():
        assert torch.equal(ck["state_dict"][k], v)
    with pytest.raises(SystemExit, match="already has an E_h"):
        bench.attach(SimpleNamespace(**{**vars(args), "ckpt": args.out}))


def test_the_prototype_scores_the_argmin_of_cached_candidates():
    em = RouteAheadEnergy(F, DT, hidden=4)
    with torch.no_grad():
        em.mlp[-1].bias.zero_()
        em.mlp[-1].weight.zero_()
    # zero energies: the argmin is candidate 0, which here is also the random one
    x = {"E_m": torch.randn(3, 5, 6 * F + 4), "fde": torch.tensor([[3.0, 1, 2, 5, 4]] * 3)}
    assert sdv_fit.val_l2({"E_m": em}, x) == {"argmin": 3.0, "best": 1.0, "random": 3.0}
