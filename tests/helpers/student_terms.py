"""Shared checks of the student's own SDV energies (E_h: inmp.model.ego_history, E_m:
inmp.model.route_ahead): each is learnable alone through L_P, joins node 0's unary only, and
is kept out of the teacher."""

from __future__ import annotations

from typing import Callable

import pytest
import torch
from omegaconf import open_dict

from inmp.jobs import teacher as T
from inmp.jobs.config import group_config
from inmp.jobs.schema import build_net
from inmp.losses.planning import planning_loss
from inmp.model.lbp import lbp
from inmp.model.transfer import init_from_teacher
from tests.test_inmp_net import PLANNER, _batch
from tests.test_slurm import minimal_cfg


def ranks_after_training(energy: Callable[[], torch.Tensor], params, target: torch.Tensor):
    """Train ``energy()`` [B, K] (one node per sample) with L_P through LBP, 150 Adam steps at
    lr 1e-2, towards the candidate indices ``target`` [B, 1]; return the marginals [B, 1, K]."""
    B = target.shape[0]
    valid = torch.ones(B, 1, dtype=torch.bool)
    opt = torch.optim.Adam(params, lr=1e-2)
    for _ in range(150):
        E = energy()
        marg, pair = lbp(E[:, None], torch.zeros(B, 1, 1, E.shape[1], E.shape[1]), valid)
        loss = planning_loss(marg, pair, valid, target)
        opt.zero_grad()
        loss.backward()
        opt.step()
    return marg


def assert_adds_to_the_sdv_unary_only(key: str, attr: str, energy: Callable) -> None:
    """A tiny net with ``model.<key>.hidden=8`` (from one without it) equals the plain net but
    for node 0's E_a, which gains ``energy(net, out, batch)`` [B, K] (its last layer randomised)."""
    cfg = group_config("model", "tiny", {})
    torch.manual_seed(0)
    net = build_net(cfg, PLANNER).eval()
    net_x = build_net(group_config("model", "tiny", {key: {"hidden": 8}}), PLANNER)
    assert init_from_teacher(net_x.eval(), net) == len(net.state_dict())
    torch.nn.init.normal_(getattr(net_x, attr).mlp[-1].weight)
    batch = _batch(cfg)
    nodes = net.gt_actor_nodes(batch)
    with torch.no_grad():
        a = net(batch, nodes=nodes, generator=torch.Generator().manual_seed(0))
        b = net_x(batch, nodes=nodes, generator=torch.Generator().manual_seed(0))
        e = energy(net_x, b, batch)
    assert torch.equal(a.E_a[:, 1:], b.E_a[:, 1:])
    assert torch.allclose(b.E_a[:, 0], a.E_a[:, 0] + e, atol=1e-6)
    assert e.abs().max() > 0


def assert_student_only(tmp_path, key: str) -> None:
    """``model.<key>`` changes neither the teacher's key nor its config (hidden 0 there), and a
    bad ``hidden`` is one error naming the field."""
    base = minimal_cfg(tmp_path)
    with open_dict(base):
        base.model[key] = {"hidden": 0}
        base.run_info = {"overrides": []}
    cfg = base.copy()
    with open_dict(cfg):
        cfg.model[key].hidden = 32
    assert T.teacher_key(cfg) == T.teacher_key(base)
    assert T.teacher_config(cfg).model[key].hidden == 0
    with pytest.raises(ValueError, match=rf"model\.{key}"):
        build_net(group_config("model", "tiny", {key: {"hidden": -2}}), PLANNER)
