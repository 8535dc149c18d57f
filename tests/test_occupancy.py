"""The dense BEV occupancy head and L_OCC (inmp.model.occupancy, inmp.losses.occupancy)."""

from __future__ import annotations

import math

import pytest
import torch

from inmp import PEDESTRIAN, VEHICLE
from inmp.core.boxes import box_corners
from inmp.core.grid import BevGrid
from inmp.losses.occupancy import agent_raster, l_occ
from inmp.model.occupancy import OccupancyHead

GRID = BevGrid(-6.0, 6.0, -5.0, 5.0, 1.0)


def _brute_raster(boxes, cls, valid, grid):
    """Cell by cell: inside = left of every counter-clockwise edge of the (inflated) corners."""
    xs, ys = grid.cell_centres()
    B, N, _ = boxes.shape
    occ = torch.zeros(B, 2, len(xs), len(ys))
    vel = torch.zeros(B, 2, len(xs), len(ys))
    for b in range(B):
        for i, x in enumerate(xs):
            for j, y in enumerate(ys):
                best = math.inf
                for n in range(N):
                    if not valid[b, n]:
                        continue
                    box = boxes[b, n].clone()
                    box[2:4] = box[2:4].clamp(min=grid.res)
                    c = box_corners(box)
                    edges = [(c[k], c[(k + 1) % 4]) for k in range(4)]
                    cross = [
                        (q[0] - p[0]) * (y - p[1]) - (q[1] - p[1]) * (x - p[0]) for p, q in edges
                    ]
                    holds_centre = (
                        abs(x - box[0]) <= grid.res / 2 and abs(y - box[1]) <= grid.res / 2
                    )
                    if min(cross) < -1e-6 and not holds_centre:
                        continue
                    occ[b, 0 if cls[b, n] == VEHICLE else 1, i, j] = 1.0
                    d = (x - box[0]) ** 2 + (y - box[1]) ** 2
                    if d < best:
                        best, vel[b, :, i, j] = d, box[5:7]
    return occ, vel


def test_agent_raster_matches_a_cell_by_cell_polygon_test():
    g = torch.Generator().manual_seed(3)
    B, N = 2, 5
    boxes = torch.cat(
        [
            torch.rand(B, N, 2, generator=g) * 10 - 5,  # x, y
            torch.tensor([1.9, 4.5]).expand(B, N, 2),
            torch.rand(B, N, 1, generator=g) * 2 * math.pi,  # yaw
            torch.randn(B, N, 2, generator=g) * 5,  # vx, vy
        ],
        -1,
    )
    boxes[0, 4, 2:4] = 0.7  # a pedestrian: smaller than a cell, still covers its centre cell
    cls = torch.full((B, N), VEHICLE)
    cls[0, 4] = PEDESTRIAN
    valid = torch.ones(B, N, dtype=torch.bool)
    valid[1, 3] = False
    occ, vel = agent_raster(boxes, cls, valid, GRID)
    ref_occ, ref_vel = _brute_raster(boxes, cls, valid, GRID)
    assert occ.shape == (B, 2, 12, 10) and vel.shape == (B, 2, 12, 10)
    assert torch.equal(occ, ref_occ)
    assert torch.allclose(vel, ref_vel)
    assert occ[0, 1].sum() >= 1  # the pedestrian
    assert occ[:, 0].sum() > 4 * 6  # each car covers several cells


def test_agent_raster_of_an_axis_aligned_car_by_hand():
    boxes = torch.tensor([[[0.5, 0.5, 1.9, 4.5, 0.0, 3.0, -1.0]]])
    occ, vel = agent_raster(boxes, torch.tensor([[VEHICLE]]), torch.tensor([[True]]), GRID)
    xs, ys = GRID.cell_centres()
    cells = {(float(xs[i]), float(ys[j])) for i, j in occ[0, 0].nonzero().tolist()}
    # x in [-1.75, 2.75] holds centres -1.5 .. 2.5; y in [-0.45, 1.45] holds 0.5 only
    assert cells == {(x, 0.5) for x in (-1.5, -0.5, 0.5, 1.5, 2.5)}
    assert occ[0, 1].sum() == 0
    assert torch.equal(vel[0, :, occ[0, 0] > 0].T, torch.tensor([[3.0, -1.0]] * 5))


def test_l_occ_by_hand():
    occ_t = torch.zeros(1, 2, 2, 1)
    occ_t[0, 0, 0, 0] = 1.0
    vel_t = torch.zeros(1, 2, 2, 1)
    vel_t[0, :, 0, 0] = torch.tensor([10.0, 0.0])
    logits = torch.tensor([0.0, 1.0, -1.0, 2.0]).view(1, 2, 2, 1)
    vel = torch.tensor([0.5, 9.0, 0.0, 9.0]).view(1, 2, 2, 1)  # cell (1, 0) is empty: ignored
    a, gm = 0.25, 2.0

    def fl(x, t):
        p = torch.sigmoid(torch.tensor(x))
        pt = p if t else 1 - p
        return -(a if t else 1 - a) * (1 - pt) ** gm * torch.log(pt)

    focal = fl(0.0, 1) + fl(1.0, 0) + fl(-1.0, 0) + fl(2.0, 0)
    # vel target / vel_scale 10 = (1, 0); prediction (0.5, 0): SL1 with beta 1/9
    sl1 = 0.5 - 0.5 / 9
    got = l_occ(logits, vel, occ_t, vel_t, vel_scale=10.0, gamma=gm, alpha=a)
    assert got.item() == pytest.approx(float(focal + sl1), rel=1e-5)
    with pytest.raises(ValueError, match="must match"):
        l_occ(logits, vel, occ_t[:, :1], vel_t, 10.0)


def test_head_starts_at_the_prior_and_trains_toward_its_targets():
    torch.manual_seed(0)
    head = OccupancyHead(8, 16, prior=0.01)
    f = torch.randn(2, 8, 12, 10)
    logits, vel = head(f)
    assert logits.shape == (2, 2, 12, 10) and vel.shape == (2, 2, 12, 10)
    assert torch.sigmoid(logits).mean().item() == pytest.approx(0.01, rel=0.1)
    boxes = torch.tensor([[[0.0, 0.0, 1.9, 4.5, 0.3, 8.0, 1.0]]] * 2)
    occ_t, vel_t = agent_raster(
        boxes.view(2, 1, 7), torch.full((2, 1), VEHICLE), torch.ones(2, 1, dtype=torch.bool), GRID
    )
    opt = torch.optim.Adam(head.parameters(), lr=1e-2)
    first = None
    for _ in range(150):
        loss = l_occ(*head(f), occ_t, vel_t, 10.0)
        first = first if first is not None else loss.item()
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert loss.item() < 0.2 * first
    logits, vel = head(f)
    on = occ_t[:, 0] > 0
    assert (torch.sigmoid(logits[:, 0])[on] > 0.5).all()
    assert torch.allclose(vel.permute(0, 2, 3, 1)[on] * 10.0, torch.tensor([8.0, 1.0]), atol=0.5)
    with pytest.raises(ValueError, match="occupancy_hidden"):
        OccupancyHead(8, 0)


def _module_cfg(hidden: int, lam: float) -> dict:
    from inmp.jobs.config import group_config

    return {
        "model": group_config("model", "tiny", {"occupancy_hidden": hidden}),
        "planner": group_config("planner", "interactive", {"iters": 3}),
        "seed": 0,
        "loss": group_config(
            "loss", "default", {"do": False, "dp": False, "df": False, "lambda_occ": lam}
        ),
        "optim": group_config("optim", "adam"),
        "trainer": {"max_steps": 1},
    }


def test_the_module_trains_l_occ_only_when_asked_and_refuses_it_without_a_head():
    from inmp.jobs.legacy import upgrade
    from inmp.lit.modules import InmpModule
    from tests.helpers.fakes import random_batch

    torch.manual_seed(0)
    module = InmpModule(_module_cfg(8, 2.0)).train()
    cfg = module.net.bev_cfg
    batch = random_batch(2, cfg.image_size, cfg.grid.shape, T=cfg.num_past)
    terms = module.loss_terms(batch, 0)
    occ, vel = agent_raster(batch.agent_boxes, batch.agent_cls, batch.agent_valid, cfg.grid)
    out = module.net(batch, nodes=module.net.gt_nodes(batch), run_detection=False)
    ref = l_occ(*out.occupancy, occ, vel, module.net.anchor_cfg.vel_scale)
    assert terms["L_OCC"].item() == pytest.approx(ref.item(), rel=1e-5)
    without = {k: v for k, v in terms.items() if k != "L_OCC"}
    assert module.total(terms).item() == pytest.approx(
        module.total(without).item() + 2.0 * ref.item(), rel=1e-5
    )
    module.total(terms).backward()
    assert module.net.occupancy.net[0].weight.grad.abs().sum() > 0
    # eval mode (inference) skips the head; no head, no term
    assert module.net.eval()(batch, generator=torch.Generator().manual_seed(0)).occupancy is None
    plain = InmpModule(_module_cfg(0, 0.0)).train()
    assert plain.net.occupancy is None and "L_OCC" not in plain.loss_terms(batch, 0)
    with pytest.raises(ValueError, match="occupancy_hidden"):
        InmpModule(_module_cfg(0, 1.0))
    # a run config written before the head existed loads as the network it trained
    old = _module_cfg(0, 0.0)
    del old["model"]["occupancy_hidden"], old["loss"]["lambda_occ"]
    assert InmpModule(upgrade(old)).net.occupancy is None
