"""State noise on the teacher-forced actor nodes (inmp.model.node_noise) and E_a's features at
a node's own cell (model.unary.node_feature)."""

from __future__ import annotations

import math

import pytest
import torch

from inmp.core.grid import BevGrid
from inmp.jobs.config import group_config
from inmp.losses.config import LossConfig
from inmp.model.energy import UnaryEnergy
from inmp.model.inmp import Nodes
from inmp.model.node_noise import perturb_actor_nodes, state_noise

STD = (0.9, 0.2, 0.04, 1.2)


def _nodes(B: int = 2, V: int = 4) -> Nodes:
    g = torch.Generator().manual_seed(3)
    state = torch.rand(B, V, 4, generator=g) * torch.tensor([40.0, 10.0, 6.28, 20.0])
    valid = torch.ones(B, V, dtype=torch.bool)
    valid[1, -1] = False
    return Nodes(
        state=state,
        size=torch.ones(B, V, 2),
        cls=torch.zeros(B, V, dtype=torch.long),
        valid=valid,
        gt=torch.zeros(B, V, 8, 3),
        gt_valid=valid.clone(),
        source=torch.zeros(B, V - 1, dtype=torch.long),
    )


def _gens(B: int, seed: int = 0) -> list[torch.Generator]:
    return [torch.Generator().manual_seed(seed + b) for b in range(B)]


def test_the_noise_moves_each_actor_in_its_own_heading_frame():
    nodes = _nodes()
    nodes.state[0, 1] = torch.tensor([1.0, 2.0, math.pi / 2, 5.0])
    n = state_noise((2, 3), STD, 1.0, _gens(2))
    out = perturb_actor_nodes(nodes, STD, 1.0, _gens(2))
    lon, lat, dyaw, dv = n[0, 0].tolist()
    # heading +y: along-track noise moves y, cross-track noise moves -x
    want = [1.0 - lat, 2.0 + lon, math.pi / 2 + dyaw, max(5.0 + dv, 0.0)]
    assert out.state[0, 1].tolist() == pytest.approx(want, abs=1e-5)
    assert torch.equal(out.state[:, 0], nodes.state[:, 0])  # the SDV is exact
    assert torch.equal(out.state[1, -1], nodes.state[1, -1])  # an empty slot stays as it was
    assert (out.state[..., 3] >= 0).all()
    assert torch.equal(out.gt, nodes.gt) and torch.equal(out.size, nodes.size)


def test_off_returns_the_nodes_themselves():
    nodes = _nodes()
    assert perturb_actor_nodes(nodes, (0, 0, 0, 0), 1.0, _gens(2)) is nodes
    assert perturb_actor_nodes(nodes, STD, 0.0, _gens(2)) is nodes


def test_the_noise_has_the_stds_and_the_rate_asked_for():
    n = state_noise((1, 40000), STD, 1.0, _gens(1))[0]
    assert n.std(0).tolist() == pytest.approx(list(STD), rel=0.03)
    assert n.mean(0).abs().max() < 0.02
    half = state_noise((1, 40000), STD, 0.5, _gens(1))[0]
    assert (half[:, 3] != 0).double().mean().item() == pytest.approx(0.5, abs=0.01)


def test_a_samples_noise_does_not_depend_on_its_batch():
    alone = state_noise((1, 5), STD, 0.5, [torch.Generator().manual_seed(7)])
    batch = state_noise(
        (2, 5), STD, 0.5, [torch.Generator().manual_seed(1), torch.Generator().manual_seed(7)]
    )
    assert torch.equal(alone[0], batch[1])


@pytest.mark.parametrize(
    "noise, prob, msg",
    [
        ([0.9, 0.2, 0.04], 0.5, r"loss\.node_noise=\[0\.9, 0\.2, 0\.04\] must be 4 stds"),
        ([0.9, -0.2, 0.04, 1.2], 0.5, r"loss\.node_noise=.* must be 4 stds >= 0"),
        ([0.9, 0.2, 0.04, 1.2], 1.5, r"loss\.node_noise_prob=1\.5 must be in \[0, 1\]"),
    ],
)
def test_a_bad_noise_config_is_one_error_naming_the_field(noise, prob, msg):
    node = {**group_config("loss", "default"), "node_noise": noise, "node_noise_prob": prob}
    with pytest.raises(ValueError, match=msg):
        LossConfig.of(node)


def test_training_nodes_are_noised_and_validation_nodes_are_not(tmp_path):
    from omegaconf import OmegaConf

    from inmp.lit import modules
    from tests.helpers.compose import compose
    from tests.helpers.fakes import random_batch
    from tests.test_inmp_net import _grid

    noise = ["loss.node_noise=[0.9,0.2,0.04,1.2]", "loss.node_noise_prob=0.5"]
    cfg = compose(["data=synthetic_tiny", "model=tiny", "experiment=inmp_t", *noise], tmp_path)
    c = OmegaConf.to_container(cfg, resolve=True)
    module = modules.TeacherModule(c)
    m = c["model"]
    batch = random_batch(2, m["bev"]["image_size"], _grid(m).shape, flow=True).validate()
    gt = module.net.gt_nodes(batch)
    assert gt.valid[:, 1:].any()
    with torch.no_grad():
        module.train()
        noisy, _ = module.forward_train(batch, 0)
        module.eval()
        clean, _ = module.forward_train(batch, 0)
    assert torch.equal(clean.nodes.state, gt.state)
    moved = (noisy.nodes.state - gt.state).abs().sum(-1) > 0
    assert not moved[:, 0].any() and moved[:, 1:][gt.valid[:, 1:]].any()


def _unary(node_feature: bool) -> UnaryEnergy:
    torch.manual_seed(0)
    return UnaryEnergy(4, BevGrid(-32, 32, -32, 32, 1.0), 8, hidden=16, node_feature=node_feature)


def test_e_a_sees_the_nodes_own_cell_only_with_node_features():
    # one node at the origin whose candidates all lie >= 10 m ahead: only node_feature reads
    # F_b under the node itself
    state = torch.tensor([[[0.0, 0.0, 0.0, 20.0]]])
    t = torch.arange(1, 9, dtype=torch.float32) * 0.5
    cand = torch.zeros(1, 1, 3, 8, 3)
    for k, a in enumerate((-1.0, 0.0, 1.0)):
        cand[0, 0, k, :, 0] = 10.0 + 20.0 * t + 0.5 * a * t**2
    F_b = torch.randn(1, 4, 64, 64)
    here = F_b.clone()
    here[..., 29:35, 29:35] += 5.0  # the cells around (0, 0) only
    for nf in (False, True):
        e = _unary(nf)
        with torch.no_grad():
            changed = not torch.allclose(e(F_b, cand, state), e(here, cand, state))
        assert changed == nf
    # zero weights on the new columns: exactly the E_a without them (how an old E_a carries over)
    plain, wide = _unary(False), _unary(True)
    with torch.no_grad():
        w = wide.mlp[0].weight
        w.zero_()
        w[:, : plain.mlp[0].in_features] = plain.mlp[0].weight
        for (_, a), (_, b) in zip(plain.state_dict().items(), wide.state_dict().items()):
            if a.shape == b.shape:
                b.copy_(a)
        assert torch.allclose(wide(here, cand, state), plain(here, cand, state), atol=1e-6)
