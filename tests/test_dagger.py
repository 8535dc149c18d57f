"""The DAgger labeller (inmp.closed_loop.dagger) and its DART prototype
(benchmarks/bench_dagger.py): the expert's future from a copy of a live world, and windows
built from it exactly as a stored window is."""

from __future__ import annotations

import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch

sys.path.insert(0, str(Path(__file__).parents[1] / "benchmarks"))
import bench_dagger as dagger  # noqa: E402
from inmp.closed_loop import dagger as labels  # noqa: E402
from inmp.core.grid import BevGrid  # noqa: E402
from inmp.data.windows import WindowConfig, window_geometry  # noqa: E402
from inmp.jobs.config import group_config  # noqa: E402
from inmp.jobs.schema import build_net  # noqa: E402
from inmp.world.expert import ExpertDriver  # noqa: E402
from inmp.world.rollout import to_episode  # noqa: E402
from inmp.world.sim import World, WorldConfig  # noqa: E402
from tests.test_inmp_net import PLANNER  # noqa: E402

WORLD = WorldConfig(scenario="merge", duration_s=12.0, vehicles=16)


def test_expert_future_leaves_the_world_alone_and_is_the_experts_continuation():
    w = World(WORLD, 7)
    expert = ExpertDriver(w)
    for _ in range(20):
        w.step(*expert.act())
    before = w.agents()["states"].copy()
    frames, cmds = labels.expert_future(w, 15)
    assert np.array_equal(w.agents()["states"], before) and len(frames) == len(cmds) == 15
    for f in frames:  # the expert on the ramp, not changing lanes: a fresh one drives alike
        w.step(*expert.act())
        assert np.allclose(f["states"][0], w.agents()["states"][0])


def test_labelled_windows_equal_the_stored_windows_of_an_expert_episode():
    """With the expert itself driving, each labelled window is the one window_geometry cuts
    from the recorded episode: the SDV's GT future, route, past and speed alike."""
    model = group_config("model", "tiny", {})
    net = build_net(model, PLANNER)
    data = {  # the parts of a checkpoint's data config the labeller reads
        "window": {"max_agents": 8, "route_points": 20, "route_branches": 3},
        "grid": {k: v for k, v in model["bev"]["grid"].items() if k != "_target_"},
        "image_size": model["bev"]["image_size"],
    }
    policy = SimpleNamespace(module=SimpleNamespace(net=net))
    w = World(WORLD, 7)
    expert, hook = ExpertDriver(w), labels.Labeller(data, every=5)
    frames, cmds = [], []
    for _ in range(80):
        frames.append(w.agents())
        cmds.append(w.command())
        hook(w, policy)
        w.step(*expert.act())
    rows = {k: torch.cat(v) for k, v in hook.rows.items()}
    assert rows["t0"].tolist() == list(range(20, 80, 5))  # a full 2-s past, at 2 Hz
    cfg, grid = WindowConfig(**data["window"]), BevGrid(**data["grid"])
    ep = to_episode(w, frames, cmds)
    for i, t0 in enumerate(rows["t0"].tolist()[:4]):  # the recorded 8 s hold their 4-s future
        geom = window_geometry(ep, t0, cfg, grid)
        assert torch.allclose(rows["gt"][i], torch.from_numpy(geom["ego_future"]).float())
        assert torch.allclose(rows["route"][i], torch.from_numpy(geom["route"]).float())
        assert torch.allclose(rows["ego_past"][i], torch.from_numpy(geom["ego_past"]).float())
        assert float(rows["ego_speed"][i]) == float(np.float32(geom["ego_speed"]))
    assert rows["gt_valid"].all() and (rows["episode"] == 7).all()


def test_detection_nodes_are_those_the_policy_planned_against_at_the_same_t0():
    """The policy plans at t0 in its act after the hook's t0 call: the row waits one step and
    takes the actors of that plan (box (x, y, w, l, yaw, vx, vy) -> node (x, y, yaw, speed))."""
    model = group_config("model", "tiny", {})
    data = {
        "window": {"max_agents": 8, "route_points": 20, "route_branches": 3},
        "grid": {k: v for k, v in model["bev"]["grid"].items() if k != "_target_"},
        "image_size": model["bev"]["image_size"],
    }
    policy = SimpleNamespace(module=SimpleNamespace(net=build_net(model, PLANNER)), last={})
    w = World(WORLD, 7)
    expert, hook = ExpertDriver(w), labels.Labeller(data, every=5, detections=True)
    for step in range(32):  # t0 = 30's row completes at the 32nd call
        hook(w, policy)
        box = torch.tensor([[float(step), 1.0, 2.0, 4.0, 0.1, 3.0, 4.0]])  # "planned" at step
        out = {"actor_boxes": box, "actor_valid": torch.ones(1, dtype=torch.bool)}
        policy.last = {"out": {**out, "actor_cls": torch.ones(1, dtype=torch.long)}}
        w.step(*expert.act())
    rows = {k: torch.cat(v) for k, v in hook.rows.items()}
    assert rows["t0"].tolist() == [20, 25, 30]
    want = torch.tensor([[t, 1.0, 0.1, 5.0] for t in (20.0, 25.0, 30.0)])
    assert torch.allclose(rows["det_state"][:, 0], want)
    assert rows["det_valid"].all() and (rows["det_cls"] == 1).all()


def test_a_noiseless_noisy_expert_drives_exactly_as_the_expert():
    w1, w2 = World(WORLD, 7), World(WORLD, 7)
    policy, expert = dagger.NoisyExpert((0.0, 0.0), tau=2.0), ExpertDriver(w2)
    policy.reset(w1)
    for _ in range(60):
        a, b = policy.act(w1), expert.act()
        assert a == b
        w1.step(*a)
        w2.step(*b)


def test_the_noisy_experts_noise_is_the_stated_ar1_process_seeded_by_the_episode():
    """Stationary std sigma per channel, lag-1 correlation exp(-dt / tau), added to the
    expert's own action; the same episode seed draws the same noise and speed offset."""
    sigma, tau = np.array([1.5, 0.02]), 2.0
    w = World(WORLD, 7)
    policy = dagger.NoisyExpert(tuple(sigma), tau=tau, speed=(1.0, 4.0))
    policy.reset(w)
    v0 = ExpertDriver(w).v0
    assert 1.0 <= policy.driver.v0 - v0 <= 4.0
    clean = policy.driver.act()  # the world does not move: the expert's action is fixed
    noise = []
    for _ in range(20000):
        acc, steer = policy.act(w)
        assert np.allclose((acc - clean[0], steer - clean[1]), policy.noise)
        noise.append(policy.noise.copy())
    x = np.array(noise)
    assert np.allclose(x.std(0), sigma, rtol=0.1)
    lag1 = [np.corrcoef(x[1:, i], x[:-1, i])[0, 1] for i in range(2)]
    assert np.allclose(lag1, np.exp(-w.dt / tau), atol=0.02)
    again = dagger.NoisyExpert(tuple(sigma), tau=tau, speed=(1.0, 4.0))
    again.reset(World(WORLD, 7))
    assert again.driver.v0 == policy.driver.v0
    first = [again.act(w) for _ in range(3)]
    policy.reset(World(WORLD, 7))
    assert [policy.act(w) for _ in range(3)] == first
    policy.reset(World(WORLD, 8))
    assert policy.driver.v0 != again.driver.v0


def test_the_noisy_experts_gap_acceptance_is_scaled_per_episode():
    w = World(WORLD, 7)
    policy = dagger.NoisyExpert((0.0, 0.0), tau=2.0, gaps=(0.2, 0.6))
    policy.reset(w)
    expert = ExpertDriver(w)
    ratios = {k: getattr(policy.driver, k) / getattr(expert, k) for k in dagger.GAP_KEYS}
    f = ratios["min_gap"]
    assert 0.2 <= f <= 0.6 and np.allclose(list(ratios.values()), f)
    assert policy.driver.v0 == expert.v0 and policy.driver.follow_headway == expert.follow_headway
    policy.reset(World(WORLD, 8))
    assert policy.driver.min_gap / expert.min_gap != f


def test_the_perceiver_runs_beside_the_noisy_expert_and_only_its_detections_are_read():
    class Perceiver:  # records its calls; its action must not reach the world
        module, data_cfg = "net", {"grid": 1}

        def reset(self, world):
            self.calls, self.last = 0, {}

        def act(self, world):
            self.calls += 1
            self.last = {"out": self.calls}
            return 99.0, 99.0

    w1, w2 = World(WORLD, 7), World(WORLD, 7)
    policy = dagger.NoisyExpert((0.0, 0.0), tau=2.0, perceiver=Perceiver())
    policy.reset(w1)
    expert = ExpertDriver(w2)
    for step in range(1, 11):
        a, b = policy.act(w1), expert.act()
        assert a == b
        assert policy.perceiver.calls == step and policy.last == {"out": step}
        w1.step(*a)
        w2.step(*b)
    assert (policy.module, policy.data_cfg) == ("net", {"grid": 1})


def test_merge_ignores_follow_route_and_refuses_another_prior(tmp_path):
    """follow_route is the fit's choice (bench_route_prior fit --follow-route), so windows driven
    by a route-following SDV merge with plain ones; another SDV prior is refused."""
    sampler = {"num_candidates": 4, "ego": {"accel_range": [-4.0, 2.0]}}

    def part(name, n, **ego):
        meta = {"sampler": {**sampler, "ego": {**sampler["ego"], **ego}}, "num_past": 5}
        torch.save({"state": torch.full((n, 4), float(n)), "meta": meta}, tmp_path / name)
        return str(tmp_path / name)

    a, b = part("a.pt", 2), part("b.pt", 3, follow_route=True)
    out = tmp_path / "m.pt"
    dagger.merge(SimpleNamespace(parts=[a, b], out=str(out)))
    m = torch.load(out, weights_only=False)
    assert m["state"][:, 0].tolist() == [2.0, 2.0, 3.0, 3.0, 3.0]
    assert m["meta"]["sampler"]["ego"] == {"accel_range": [-4.0, 2.0]}
    c = part("c.pt", 1, accel_range=[-5.0, 3.0])
    with pytest.raises(SystemExit, match="different sampler"):
        dagger.merge(SimpleNamespace(parts=[a, c], out=str(out)))


def test_attach_gives_the_checkpoint_the_candidates_the_terms_were_fitted_on(tmp_path):
    import bench_route_prior as prior_bench

    def attach(follow: bool) -> dict:
        model = {"sampler": {"ego": {"accel_range": [-4.0, 2.0]}}, "route_ahead": {}}
        torch.save(
            {"hyper_parameters": {"cfg": {"model": model}}, "state_dict": {}}, tmp_path / "a.ckpt"
        )
        hp = {"hidden": 8, "history": False, "stream": True, "gaps": True, "follow_route": follow}
        torch.save({"terms": {}, "hp": hp}, tmp_path / "p.pt")
        args = SimpleNamespace(ckpt=str(tmp_path / "a.ckpt"), prior=str(tmp_path / "p.pt"))
        prior_bench.attach(SimpleNamespace(**vars(args), out=str(tmp_path / "b.ckpt"), scale=2.0))
        return torch.load(tmp_path / "b.ckpt", weights_only=False)["hyper_parameters"]["cfg"][
            "model"
        ]

    on, off = attach(True), attach(False)
    assert on["sampler"]["ego"] == {"accel_range": [-4.0, 2.0], "follow_route": True}
    assert off["sampler"]["ego"]["follow_route"] is False
    assert on["route_ahead"] == {"hidden": 8, "stream": True, "gaps": True}


def test_an_ensemble_of_fits_is_one_wider_mlp_with_their_mean_energy(tmp_path):
    import bench_route_prior as prior_bench
    from inmp.model.interaction import zero_energy_mlp

    torch.manual_seed(0)
    mlps, paths = [], []
    for i, h in enumerate((4, 6)):
        m = zero_energy_mlp(5, h)
        torch.nn.init.normal_(m[-1].weight)
        mlps.append(m)
        hp = {"hidden": h, "history": False, "stream": True}
        sd = {f"mlp.{k}": v for k, v in m.state_dict().items()}  # as RouteAheadEnergy's
        torch.save({"terms": {"E_m": sd}, "hp": hp}, tmp_path / f"{i}.pt")
        paths.append(str(tmp_path / f"{i}.pt"))
    prior_bench.ensemble(SimpleNamespace(parts=paths, out=str(tmp_path / "e.pt")))
    e = torch.load(tmp_path / "e.pt", weights_only=False)
    assert e["hp"] == {"hidden": 10, "history": False, "stream": True}
    wide = zero_energy_mlp(5, 10)
    wide.load_state_dict({k.removeprefix("mlp."): v for k, v in e["terms"]["E_m"].items()})
    x = torch.randn(7, 5)
    with torch.no_grad():
        torch.testing.assert_close(wide(x), (mlps[0](x) + mlps[1](x)) / 2)
    torch.save(
        {"terms": {}, "hp": {"hidden": 4, "history": True, "stream": True}}, tmp_path / "o.pt"
    )
    with pytest.raises(SystemExit, match="different terms"):
        prior_bench.ensemble(SimpleNamespace(parts=[paths[0], str(tmp_path / "o.pt")], out="x"))


def test_labels_fall_on_planning_steps_at_a_divisor_of_the_replan_rate():
    assert labels.label_every(10, 2.0, 2.0) == 5  # every plan
    assert labels.label_every(10, 2.0, 1.0) == 10  # every second plan
    assert labels.label_every(10, 2.0, 0.5) == 20
    for bad in (4.0, 1.5):  # faster than planning; between two plans
        with pytest.raises(ValueError, match="label_hz"):
            labels.label_every(10, 2.0, bad)
