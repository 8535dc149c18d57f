"""InmpNet end to end: shapes and gradient flow through every stage, on the tiny preset."""

from __future__ import annotations

import pytest
import torch

from inmp.core.grid import BevGrid
from inmp.jobs.config import group_config
from inmp.jobs.schema import build, build_net
from tests.helpers.fakes import random_batch


def _model_cfg(name: str, **overrides) -> dict:
    return group_config("model", name, overrides)


PLANNER = group_config("planner", "interactive", {"iters": 3, "yield_prob": 1.0})


def _batch(cfg, B=2, flow=False):
    grid = _grid(cfg)
    return random_batch(B, cfg["bev"]["image_size"], grid.shape, flow=flow).validate()


def _grid(cfg: dict) -> BevGrid:
    return build(cfg["bev"]["grid"])


def test_tiny_forward_backward_reaches_every_stage():
    torch.manual_seed(0)
    cfg = _model_cfg("tiny")
    net = build_net(cfg, PLANNER)
    batch = _batch(cfg)
    nodes = net.gt_nodes(batch)
    V, K = cfg["max_actors"] + 1, cfg["sampler"]["num_candidates"]
    # nearest valid GT agents first, the invalid slot excluded
    assert nodes.valid.shape == (2, V) and bool(nodes.valid[:, 0].all())
    assert int(nodes.valid[0].sum()) == min(cfg["max_actors"], 5) + 1
    cand, U = net.candidates(nodes, torch.Generator().manual_seed(1))
    assert cand.shape == (2, V, K, 8, 3)
    # the GT future is candidate 0 of every node whose future is known, and in U
    assert torch.allclose(cand[:, 0, 0], batch.ego_future)
    assert bool(U[:, 0, 0].all())
    out = net(batch, nodes=nodes, cand=cand, U_mask=U, run_detection=False)
    X, Y = _grid(cfg).shape
    assert out.F_b.shape[2:] == (X, Y)
    assert out.plan.marginals.shape == (2, V, K)
    assert torch.allclose(out.plan.marginals.sum(-1), torch.ones(2, V), atol=1e-4)
    loss = (
        out.E_a.mean() + out.cls_logits.mean() + out.reg.mean() + out.plan.marginals[..., 0].mean()
    )
    loss.backward()
    grads = {n: p.grad for n, p in net.named_parameters()}
    assert any(
        g is not None and g.abs().sum() > 0
        for n, g in grads.items()
        if n.startswith("encoder.image")
    )
    assert any(
        g is not None and g.abs().sum() > 0 for n, g in grads.items() if n.startswith("E_a.")
    )


def test_inference_plans_against_its_own_detections():
    cfg = _model_cfg("tiny")
    net = build_net(cfg, PLANNER).eval()
    batch = _batch(cfg)
    batch.ego_future[..., 1] = 0.3 * torch.arange(1, 9)  # not a constant-velocity line
    with torch.no_grad():
        out = net(batch)
    assert out.detections is not None and out.U_mask is None
    # no ground truth leaks into inference: the expert's future is not among the candidates
    assert not torch.isclose(out.cand[:, 0], batch.ego_future[:, None]).all(-1).all(-1).any()
    n_det = out.detections.valid.sum(1)
    assert torch.equal(out.nodes.valid[:, 1:].sum(1), n_det.clamp(max=cfg["max_actors"]))
    assert out.ego_plan.shape == (2, 8, 3)
    assert out.actor_predictions.shape == (2, cfg["max_actors"], 8, 3)


def test_teacher_uses_flow_and_requires_it():
    cfg = _model_cfg("tiny", bev={"use_flow": True})
    net = build_net(cfg, PLANNER)
    with pytest.raises(Exception, match="flow"):
        net(_batch(cfg, flow=False))
    out = net(_batch(cfg, flow=True))
    assert torch.isfinite(out.F_b).all()


def test_paper_preset_shapes():
    cfg = _model_cfg("paper")
    net = build_net(cfg, {**PLANNER, "iters": 2}).eval()
    batch = _batch(cfg, B=1)
    with torch.no_grad():
        nodes = net.gt_nodes(batch)
        out = net(batch, nodes=nodes, run_detection=False)
    assert out.F_b.shape == (1, net.bev_cfg.bev_channels, 200, 200)
    assert out.cand.shape == (1, 17, 100, 8, 3)
    assert out.plan.conditionals.shape == (1, 100, 16, 100)


def test_grad_frames_changes_cost_not_values():
    cfg = _model_cfg("tiny")
    torch.manual_seed(0)
    full = build_net(cfg, PLANNER).eval()  # eval: BatchNorm uses running stats in both
    torch.manual_seed(0)
    part = build_net(_model_cfg("tiny", bev={"grad_frames": 1}), PLANNER).eval()
    part.load_state_dict(full.state_dict())
    batch = _batch(cfg)
    a, b = full.encode(batch), part.encode(batch)
    assert torch.allclose(a, b, atol=1e-5)
    b.sum().backward()
    g = [p.grad for n, p in part.named_parameters() if n.startswith("encoder.image")]
    assert any(x is not None and x.abs().sum() > 0 for x in g)


def test_gt_perception_nodes_are_the_gt_agents_without_futures():
    """perception=gt: the actors are the nearest GT agents with their exact present state, and
    no future (no GT candidate) for anyone, the SDV included."""
    cfg = _model_cfg("tiny")
    net = build_net(cfg, PLANNER).eval()
    batch = _batch(cfg)
    batch.ego_future[..., 1] = 0.3 * torch.arange(1, 9)  # not a constant-velocity line
    nodes = net.gt_actor_nodes(batch)
    assert not nodes.gt_valid.any() and not nodes.gt.any()
    for b in range(batch.batch_size):
        for n, src in enumerate(nodes.source[b].tolist()):
            if src < 0:
                assert not nodes.valid[b, n + 1]
                continue
            box = batch.agent_boxes[b, src]
            assert nodes.valid[b, n + 1] and batch.agent_valid[b, src]
            expect = torch.stack([box[0], box[1], box[4], torch.hypot(box[5], box[6])])
            assert torch.allclose(nodes.state[b, n + 1], expect)
            assert torch.equal(nodes.size[b, n + 1], box[2:4])
            assert nodes.cls[b, n + 1] == batch.agent_cls[b, src]
        # the nearest valid agents, as many as fit
        d = torch.linalg.vector_norm(batch.agent_boxes[b, :, :2], dim=-1)
        d[~batch.agent_valid[b]] = float("inf")
        k = min(int(batch.agent_valid[b].sum()), cfg["max_actors"])
        assert set(nodes.source[b][:k].tolist()) == set(d.argsort()[:k].tolist())
    with torch.no_grad():
        out = net(batch, nodes=nodes, run_detection=False)
    assert out.U_mask is None and out.detections is None
    assert not torch.isclose(out.cand[:, 0], batch.ego_future[:, None]).all(-1).all(-1).any()


def test_planner_mode_switch_changes_only_the_cost():
    cfg = _model_cfg("tiny")
    net = build_net(cfg, PLANNER).eval()
    batch = _batch(cfg)
    outs = {}
    for mode in ("interactive", "non_interactive"):
        net.set_planner_mode(mode)
        with torch.no_grad():
            outs[mode] = net(batch, generator=torch.Generator().manual_seed(0))
    a, b = outs["interactive"], outs["non_interactive"]
    assert torch.equal(a.cand, b.cand) and torch.equal(a.E_a, b.E_a)
    assert torch.allclose(a.plan.marginals, b.plan.marginals)
    assert a.plan.conditionals is not None and b.plan.conditionals is None
    with pytest.raises(ValueError, match="planner.mode"):
        net.set_planner_mode("greedy")


def test_a_scene_plans_the_same_alone_and_anywhere_in_a_batch():
    # candidates are seeded per sample from its identity (issue: episode 10000 at t0=20 planned
    # right in training's BEV picture and left in the notebook)
    from inmp.core.sample import collate
    from inmp.lit.modules import InmpModule, candidate_generators
    from inmp.report.figures import sample_of

    torch.manual_seed(0)
    cfg = _model_cfg("tiny")
    module = InmpModule(
        {
            "model": cfg,
            "planner": PLANNER,
            "seed": 3,
            "loss": group_config("loss", "default", {"do": False, "dp": False, "df": False}),
            "optim": group_config("optim", "adam"),
            "trainer": {"max_steps": 1},
        }
    ).eval()
    batch = _batch(cfg, B=3)
    batch.meta = [{"source": "fake", "episode": 7, "t0": t} for t in (4, 5, 6)]
    together = module.plan(batch)
    swapped = module.plan(collate([sample_of(batch, b) for b in (2, 0, 1)]))
    for b in range(3):
        alone = module.plan(collate([sample_of(batch, b)]))
        assert torch.allclose(alone["ego_plan"][0], together["ego_plan"][b], atol=1e-5)
        assert torch.allclose(swapped["ego_plan"][(b + 1) % 3], together["ego_plan"][b], atol=1e-5)
    # the identity, not the content, seeds them: another t0 draws other candidates
    net = module.net
    nodes = net.gt_actor_nodes(batch)
    c1, _ = net.candidates(nodes, candidate_generators(batch.meta, 3, -1, 3), with_gt=False)
    c2, _ = net.candidates(nodes, candidate_generators(batch.meta[::-1], 3, -1, 3), with_gt=False)
    assert not torch.allclose(c1[0], c2[0])
    with pytest.raises(ValueError, match="one per sample"):
        net.candidates(nodes, candidate_generators(batch.meta, 3, -1, 3)[:2], with_gt=False)


def test_inference_overrides_reach_the_net_and_change_only_what_they_name():
    """inference={yield_prob, score_thresh, goal_weight, safety_weight, d_safe}
    (inmp.closed_loop.modes): pi = 0 gives f_NI's cost, the threshold filters the detections, w_g
    scales E_g, lambda = 0 drops E_s from the SDV's cost only, d_safe sets E_s's eval margin;
    bad keys are refused."""
    from types import SimpleNamespace

    from inmp.closed_loop.modes import apply_inference, check_inference, output_suffix

    torch.manual_seed(0)
    cfg = _model_cfg("tiny")
    net = build_net(cfg, PLANNER).eval()
    module = SimpleNamespace(net=net)
    batch = _batch(cfg)
    nodes = net.gt_actor_nodes(batch)
    cand, _ = net.candidates(nodes, torch.Generator().manual_seed(3), with_gt=False)

    def run(**kw):
        return net(batch, nodes=nodes, cand=cand, run_detection=True, **kw)

    base = run()
    w0 = float(net.E_g.weight().detach())
    assert apply_inference(module, {"yield_prob": 0.0}) == {"yield_prob": 0.0}
    hedged = run()
    net.set_planner_mode("non_interactive")
    fni = run()
    net.set_planner_mode("interactive")
    torch.testing.assert_close(hedged.plan.cost, fni.plan.cost)
    assert not torch.allclose(base.plan.cost, fni.plan.cost)
    apply_inference(module, {"score_thresh": 0.99, "goal_weight": 7.0})
    strict = run()
    assert not bool(strict.detections.valid.any())  # nothing scores 0.99 on an untrained head
    torch.testing.assert_close(strict.E_g, base.E_g * (7.0 / w0))
    apply_inference(module, {"yield_prob": 1.0, "safety_weight": 0.0})
    blind = run()  # lambda = 0: the SDV's cost ignores E_s, the marginals keep it
    torch.testing.assert_close(blind.plan.marginals, strict.plan.marginals)
    expect = (blind.plan.conditionals * blind.E_a[:, None, 1:]).sum((-1, -2))
    torch.testing.assert_close(blind.plan.cost, blind.E_a[:, 0] + blind.E_g + expect)
    assert check_inference({"score_thresh": 0.3, "yield_prob": 0.5}) == (
        ("score_thresh", 0.3),
        ("yield_prob", 0.5),
    )
    assert output_suffix("gt", None, True, {"yield_prob": 0.5}) == "_gt_yield_prob0.5_paired"
    with pytest.raises(ValueError, match=r"inference.yeld_prob is unknown"):
        check_inference({"yeld_prob": 0.5})
    with pytest.raises(ValueError, match=r"inference.yield_prob=1.5 is out of range"):
        check_inference({"yield_prob": 1.5})
    with pytest.raises(ValueError, match=r"inference.d_safe=-1.0 is out of range"):
        check_inference({"d_safe": -1})
    d = cfg["safety"]["d_safe"]
    assert net.E_s.margin == (d, d, d)
    apply_inference(module, {"d_safe": 2.5, "d_lon": 4.0, "d_actors": 1.5})
    assert net.E_s.margin == (2.5, 4.0, 1.5) and net.E_s.train().margin == (d, d, d)
    assert net.E_g.dead_end == (cfg["goal"]["dead_end_length"], 0.0)
    apply_inference(module, {"dead_end_cost": 4.0, "dead_end_length": 40.0})
    assert net.E_g.dead_end == (40.0, 4.0)
    assert net.E_g.progress_weight == 0.0
    apply_inference(module, {"progress_weight": 0.2})
    assert net.E_g.progress_weight == 0.2
    with pytest.raises(ValueError, match=r"inference.dead_end_length=0.0 is out of range"):
        check_inference({"dead_end_length": 0})
    with pytest.raises(ValueError, match="needs an INMP checkpoint"):
        apply_inference(SimpleNamespace(net=None), {"yield_prob": 0.5})


def test_config_margins_reach_E_s_in_eval_mode_only():
    """model.safety.eval_d_safe / eval_d_lon and model.drivable_weight are built into the net;
    training keeps d_safe."""
    safety = {"eval_d_safe": 2.0, "eval_d_lon": 3.0, "eval_d_actors": 2.5}
    cfg = _model_cfg("tiny", safety=safety, drivable_weight=10.0)
    net = build_net(cfg, PLANNER)
    assert net.E_s.margin == (cfg["safety"]["d_safe"],) * 3
    assert net.eval().E_s.margin == (2.0, 3.0, 2.5) and net.E_r.weight == 10.0
    goal = {"dead_end_length": 30.0, "dead_end_cost": 5.0}
    assert build_net(_model_cfg("tiny", goal=goal), PLANNER).E_g.dead_end == (30.0, 5.0)


def test_a_frozen_teacher_scores_as_in_training_whatever_its_eval_keys(monkeypatch):
    """The eval-only keys (EVAL_ONLY_KEYS) change no weight, so they must not change the
    marginals a teacher distils either: load_teacher_net undoes them."""
    from types import SimpleNamespace

    from inmp.lit import modules

    eval_keys = {
        "safety": {"eval_d_safe": 4.0, "eval_d_lon": 8.0, "eval_d_actors": 3.0},
        "drivable_weight": 60.0,
        "eval_goal_weight": 7.0,
        "goal": {"dead_end_length": 60.0, "dead_end_cost": 0.0, "eval_progress_weight": 0.5},
    }
    plain_cfg, keyed_cfg = _model_cfg("tiny"), _model_cfg("tiny", **eval_keys)
    torch.manual_seed(0)
    plain = build_net(plain_cfg, PLANNER).eval()
    keyed = build_net(keyed_cfg, PLANNER)
    keyed.load_state_dict(plain.state_dict())
    batch = _batch(plain_cfg)

    def run(net):
        with torch.no_grad():
            return net(batch, generator=torch.Generator().manual_seed(0))

    ref, before = run(plain), run(keyed.eval())
    assert not torch.allclose(ref.E_g, before.E_g)  # w_g 7, w_p and E_r act in eval mode

    monkeypatch.setattr(
        modules.TeacherModule,
        "load_from_checkpoint",
        classmethod(lambda cls, path, map_location=None: SimpleNamespace(net=keyed.train())),
    )
    teacher = modules.load_teacher_net("teacher.ckpt")
    assert not teacher.training and not any(p.requires_grad for p in teacher.parameters())
    assert teacher.E_s.margin == (plain_cfg["safety"]["d_safe"],) * 3 and teacher.E_r.weight == 0
    assert teacher.E_g.progress_weight == 0
    after = run(teacher)
    for name in ("E_a", "E_s", "E_g"):
        assert torch.allclose(getattr(after, name), getattr(ref, name)), name
    assert torch.allclose(after.plan.marginals, ref.plan.marginals)


def test_the_actors_eval_candidates_change_in_eval_mode_only():
    """model.sampler.eval_keep_speed_prob: the actors' candidates in eval mode; training and a
    teacher under use_training_energies sample as training did; the SDV's own prior never
    changes."""
    torch.manual_seed(0)
    base = _model_cfg("tiny")
    base = {**base, "sampler": {**base["sampler"], "ego": {"keep_speed_prob": 0.8}}}
    cfg = {**base, "sampler": {**base["sampler"], "eval_keep_speed_prob": 0.0}}
    net, ref = build_net(cfg, PLANNER), build_net(base, PLANNER)
    batch = _batch(cfg)
    batch.ego_speed.fill_(10.0)
    nodes = net.gt_actor_nodes(batch)
    gen = lambda: torch.Generator().manual_seed(3)  # noqa: E731

    def cand(n, training: bool) -> torch.Tensor:
        with torch.no_grad():
            return n.train(training)(batch, nodes=nodes, generator=gen()).cand

    assert torch.equal(cand(net, True), cand(ref, True))
    ev, ev_ref = cand(net, False), cand(ref, False)
    assert torch.equal(ev[:, 0], ev_ref[:, 0]) and not torch.equal(ev[:, 1:], ev_ref[:, 1:])
    net.use_training_energies()
    assert torch.equal(cand(net, False), ev_ref)
    net.set_inference(keep_speed_prob=0.0)
    assert torch.equal(cand(net, False), ev)


def test_mbr_decoding_acts_in_eval_mode_only():
    """model.eval_plan_mbr picks tau_0* by minimum Bayes risk in eval mode; training (and a
    teacher under use_training_energies) keeps the argmin of the same cost."""
    from inmp.model.planner import min_bayes_risk

    torch.manual_seed(0)
    cfg = _model_cfg("tiny", eval_plan_mbr=50.0, eval_prediction_mbr=2.0)
    net = build_net(cfg, PLANNER)
    batch = _batch(cfg)
    batch.ego_speed.fill_(10.0)  # distinct candidates (at rest many coincide)
    nodes = net.gt_actor_nodes(batch)
    E_a = net.E_a.forward

    def outlier_first(*args):  # the lowest cost on SDV candidate 1, far from the others' mass
        e = E_a(*args).clone()
        e[:, 0, 1] -= 5.0
        return e

    net.E_a.forward = outlier_first
    gen = lambda: torch.Generator().manual_seed(3)  # noqa: E731

    def run(training: bool):
        with torch.no_grad():
            return net.train(training)(batch, nodes=nodes, generator=gen())

    for out, mbr in ((run(True), False), (run(False), True)):
        q = torch.softmax(-out.plan.cost / 50.0, -1)
        want = min_bayes_risk(q, out.cand[:, 0, ..., :2]) if mbr else out.plan.cost.argmin(-1)
        assert torch.equal(out.plan.ego_index, want)
    # the two rules disagree here, so the test tells them apart
    assert not torch.equal(out.plan.ego_index, out.plan.cost.argmin(-1))
    net.use_training_energies()
    assert net.mbr == {"plan_mbr": 0.0, "prediction_mbr": 0.0}
    net.set_inference(prediction_mbr=2.0)
    assert net.mbr == {"plan_mbr": 0.0, "prediction_mbr": 2.0}
    with pytest.raises(ValueError, match="inference.plan_mbr"):
        net.set_inference(plan_mbr=-1.0)
    with pytest.raises(ValueError, match="model.eval_prediction_mbr"):
        build_net(_model_cfg("tiny", eval_prediction_mbr=-1.0), PLANNER)


def test_follow_route_samples_the_sdv_along_the_batch_route():
    """With ``sampler.ego.follow_route`` the net passes the batch's first route lane to the
    sampler (candidates, and forward without them): the SDV's constant-velocity slot then runs on
    a curved route; without the route the call is refused."""
    import math

    torch.manual_seed(0)
    cfg = _model_cfg("tiny")
    ego = {**(cfg["sampler"].get("ego") or {}), "follow_route": True}
    cfg["sampler"] = {**cfg["sampler"], "ego": ego}
    net = build_net(cfg, PLANNER).eval()
    batch = _batch(cfg, B=1)
    R, P = 60.0, batch.route.shape[2]
    th = torch.arange(P, dtype=batch.route.dtype) * 3.0 / R
    batch.route[:] = torch.stack([R * torch.sin(th), R * (1 - torch.cos(th))], -1)
    nodes = net.gt_actor_nodes(batch)
    batch.ego_speed[:] = 10.0
    nodes.state[:, 0] = torch.tensor([0.0, 0.0, 0.0, 10.0])
    cand, _ = net.candidates(nodes, torch.Generator().manual_seed(3), False, batch.route)
    xy = cand[0, 0, -1, :, :2]
    reach = min(40.0, 3.0 * (P - 2))  # 4 s at 10 m/s, inside the route's curvature table
    assert reach > 10.0 and math.isclose(
        float(xy[-1].norm()), 2 * R * math.sin(reach / (2 * R)), rel_tol=1e-2
    )
    torch.testing.assert_close(
        torch.hypot(xy[:, 0], xy[:, 1] - R), torch.full((xy.shape[0],), R), atol=1e-2, rtol=0
    )
    per_sample, _ = net.candidates(nodes, [torch.Generator().manual_seed(3)], False, batch.route)
    torch.testing.assert_close(per_sample, cand)  # the training path (one generator per sample)
    out = net(batch, nodes=nodes, generator=torch.Generator().manual_seed(3), run_detection=False)
    assert out.plan.marginals.shape[1] == nodes.state.shape[1]
    with pytest.raises(ValueError, match="follow_route"):
        net.candidates(nodes, torch.Generator().manual_seed(3), False)
