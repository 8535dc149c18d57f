"""E_x, the learned SDV-actor interaction energy (inmp.model.interaction)."""

from __future__ import annotations

import math

import pytest
import torch
from omegaconf import OmegaConf, open_dict

from inmp import PEDESTRIAN
from inmp.jobs import teacher as T
from inmp.jobs.config import group_config
from inmp.jobs.schema import build_net
from inmp.losses.planning import planning_loss
from inmp.model.interaction import InteractionEnergy
from inmp.model.lbp import lbp
from inmp.model.transfer import init_from_teacher
from tests.test_inmp_net import PLANNER, _batch
from tests.test_slurm import minimal_cfg

F, DT = 4, 0.5


def _straight(x0: float, y0: float, v: float, yaw: float = 0.0) -> torch.Tensor:
    """[F, 3] waypoints at constant speed v along yaw from (x0, y0), the first one dt ahead."""
    s = v * DT * torch.arange(1, F + 1, dtype=torch.float32)
    return torch.stack(
        [x0 + s * math.cos(yaw), y0 + s * math.sin(yaw), torch.full_like(s, yaw)], -1
    )


def _randomised(hidden: int = 8, reach: float = 25.0) -> InteractionEnergy:
    torch.manual_seed(0)
    ex = InteractionEnergy(F, hidden=hidden, reach=reach)
    torch.nn.init.normal_(ex.mlp[-1].weight)
    torch.nn.init.normal_(ex.mlp[-1].bias)
    return ex


@pytest.mark.parametrize("yaw", [0.0, math.pi / 2])
def test_features_are_the_actor_in_the_sdv_waypoints_frame(yaw):
    """An actor 8 m ahead and 3.5 m to the left of the SDV at t0, 2 m/s faster (so 1 m further
    ahead each step), in any heading."""
    c, s = math.cos(yaw), math.sin(yaw)
    ego = _straight(0.0, 0.0, 10.0, yaw)
    actor = _straight(8 * c - 3.5 * s, 8 * s + 3.5 * c, 12.0, yaw)
    cand = torch.stack([ego, actor])[None, :, None]  # [1, 2, 1, F, 3]
    cls = torch.tensor([[0, PEDESTRIAN]])
    phi, d2 = InteractionEnergy(F, hidden=4).features(cand, cls, DT)
    assert phi.shape == (1, 1, 1, 1, 3 * F + 1)
    lon = (8.0 + 2.0 * DT * torch.arange(1, F + 1)) / 20
    want = torch.stack([lon, torch.full((F,), 3.5 / 4), torch.full((F,), 2 / 10)], -1)
    assert torch.allclose(phi[0, 0, 0, 0, :-1], want.flatten(), atol=1e-5)
    assert phi[0, 0, 0, 0, -1] == 1.0  # the pedestrian flag
    assert torch.allclose(d2, torch.tensor(9.0**2 + 3.5**2), atol=1e-3)


def test_untrained_e_x_is_zero_and_a_trained_one_sits_on_the_sdv_rows_only():
    B, V, K = 2, 4, 3
    torch.manual_seed(1)
    cand = torch.randn(B, V, K, F, 3) * 4
    valid = torch.tensor([[1, 1, 1, 0], [1, 1, 1, 1]], dtype=torch.bool)
    cls = torch.zeros(B, V, dtype=torch.long)
    cand[1, 3, ..., :2] += 100.0  # out of reach of every SDV candidate
    zero = InteractionEnergy(F, hidden=8)(cand, valid, cls, DT)
    assert torch.equal(zero, torch.zeros(B, V, V, K, K))
    ex = _randomised()
    E = ex(cand, valid, cls, DT)
    assert torch.equal(E, E.permute(0, 2, 1, 4, 3))  # symmetric, as LBP needs
    assert not E[:, 1:, 1:].any()  # actor-actor pairs: none
    assert not E[0, 0, 3].any() and not E[1, 0, 3].any()  # invalid / out of reach
    # against a loop over every (sample, actor, SDV candidate, actor candidate)
    phi, _ = ex.features(cand, cls, DT)
    for b in range(B):
        for i in range(1, 3):
            for a in range(K):
                for c in range(K):
                    ref = ex.mlp(phi[b, i - 1, a, c])[0]
                    assert torch.allclose(E[b, 0, i, a, c], ref, atol=1e-6)
    assert E[:, 0, 1:3].abs().min() > 0


def test_l_p_teaches_e_x_to_keep_behind_a_lead_car():
    """Four SDV candidates at 6 / 8 / 10 / 12 m/s behind a car at 8 m/s 12 m ahead, E_a flat: only
    E_x can tell them apart, and L_P (hard target: the 8 m/s one) must teach it through LBP."""
    ego = torch.stack([_straight(0, 0, v) for v in (6.0, 8.0, 10.0, 12.0)])
    lead = torch.stack([_straight(12, 0, 8.0)] * 4)
    cand = torch.stack([ego, lead])[None]  # [1, 2, 4, F, 3]
    valid = torch.ones(1, 2, dtype=torch.bool)
    cls = torch.zeros(1, 2, dtype=torch.long)
    torch.manual_seed(0)
    ex = InteractionEnergy(F, hidden=16)
    opt = torch.optim.Adam(ex.parameters(), lr=1e-2)
    target = torch.tensor([[1, 0]])
    for _ in range(150):
        marg, pair = lbp(torch.zeros(1, 2, 4), ex(cand, valid, cls, DT), valid, iters=3)
        loss = planning_loss(marg, pair, valid, target)
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert marg[0, 0, 1] > 0.9


def test_a_tiny_net_with_e_x_plans_as_without_it_until_trained():
    cfg = group_config("model", "tiny", {})
    with_x = group_config("model", "tiny", {"interaction": {"hidden": 8}})
    torch.manual_seed(0)
    net = build_net(cfg, PLANNER).eval()
    torch.manual_seed(0)
    net_x = build_net(with_x, PLANNER).eval()
    assert net_x.E_x is not None and net.E_x is None
    # the student takes everything but E_x from a teacher without one
    assert init_from_teacher(net_x, net) == len(net.state_dict())
    batch = _batch(cfg)
    nodes = net.gt_actor_nodes(batch)  # actors for sure (an untrained detector finds none)
    assert nodes.valid[:, 1:].any()
    with torch.no_grad():
        a = net(batch, nodes=nodes, generator=torch.Generator().manual_seed(0))
        b = net_x(batch, nodes=nodes, generator=torch.Generator().manual_seed(0))
    assert torch.equal(a.E_s, b.E_s) and torch.equal(a.plan.ego_index, b.plan.ego_index)
    torch.nn.init.normal_(net_x.E_x.mlp[-1].weight)
    with torch.no_grad():
        c = net_x(batch, nodes=nodes, generator=torch.Generator().manual_seed(0))
    assert not torch.equal(a.E_s, c.E_s)


def test_e_x_is_the_students_alone(tmp_path):
    """A teacher is trained without E_x and its key ignores the student's E_x."""
    base = minimal_cfg(tmp_path)
    with open_dict(base):
        base.model.interaction = {"hidden": 0, "reach": 25.0}
    key = T.teacher_key(base)
    cfg = base.copy()
    with open_dict(cfg):
        cfg.model.interaction.hidden = 32
    assert T.teacher_key(cfg) == key
    with open_dict(cfg):
        cfg.run_info = {"overrides": []}
    teacher = T.teacher_config(cfg)
    assert teacher.model.interaction.hidden == 0 and cfg.model.interaction.hidden == 32
    assert OmegaConf.select(teacher, "model.bev.use_flow") is True


@pytest.mark.parametrize("bad", [{"hidden": -1}, {"hidden": 8, "reach": 0.0}])
def test_a_bad_interaction_config_names_the_field(bad):
    with pytest.raises(ValueError, match=r"model\.interaction"):
        build_net(group_config("model", "tiny", {"interaction": bad}), PLANNER)
