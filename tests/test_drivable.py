"""E_r (inmp.model.drivable): the off-road share of an SDV candidate against a hand-computed
raster, and its place in the network's cost (eval mode only, 0 = the paper's cost)."""

from __future__ import annotations

import pytest
import torch

from inmp.core.grid import BevGrid
from inmp.model.drivable import DrivableEnergy, offroad_fraction

GRID = BevGrid(-8.0, 8.0, -8.0, 8.0, 1.0)  # 16 x 16 cells, centres at -7.5 .. 7.5


def _road() -> torch.Tensor:
    """Drivable where |y| < 2 (cells j = 6..9), as [1, X, Y]."""
    d = torch.zeros(1, 16, 16)
    d[:, :, 6:10] = 1.0
    return d


def _cand(points: list[list[tuple[float, float]]]) -> torch.Tensor:
    xy = torch.tensor(points)  # [K, F, 2]
    return torch.cat([xy, torch.zeros(*xy.shape[:2], 1)], -1)[None]


def test_offroad_share_counts_the_waypoints_inside_the_grid_only():
    cand = _cand(
        [
            [(-6.5, 0.5), (-2.5, 0.5), (2.5, -0.5), (6.5, 0.5)],  # on the road: 0
            [(-6.5, 0.5), (-2.5, 5.5), (2.5, 6.5), (6.5, 0.5)],  # 2 of 4 off: 0.5
            [(-6.5, 5.5), (30.0, 0.5), (40.0, 5.0), (50.0, 0.0)],  # 1 inside, off: 1
            [(20.0, 0.0), (30.0, 0.0), (40.0, 0.0), (50.0, 0.0)],  # none inside: 0
        ]
    )
    got = offroad_fraction(cand, _road(), GRID)
    torch.testing.assert_close(got, torch.tensor([[0.0, 0.5, 1.0, 0.0]]))


def test_offroad_share_is_bilinear_between_cell_centres():
    # y = 2.0 lies halfway between the centres 1.5 (drivable) and 2.5 (not): D = 0.5
    cand = _cand([[(0.5, 2.0)] * 4])
    torch.testing.assert_close(offroad_fraction(cand, _road(), GRID), torch.tensor([[0.5]]))


def test_E_r_is_off_in_training_and_at_weight_zero():
    e = DrivableEnergy(GRID, weight=3.0)
    hd_map = torch.cat([_road(), torch.zeros(3, 16, 16)])[None]
    cand = _cand([[(0.5, 5.5)] * 4])
    assert e.train()(cand, hd_map) is None
    torch.testing.assert_close(e.eval()(cand, hd_map), torch.tensor([[3.0]]))
    e.set_weight(0.0)
    assert e(cand, hd_map) is None
    with pytest.raises(ValueError, match="drivable_weight"):
        e.set_weight(-1.0)


def test_the_network_adds_E_r_to_the_SDV_unary_in_eval_mode():
    from inmp.jobs.config import group_config
    from inmp.jobs.schema import build_net
    from tests.helpers.fakes import random_batch

    torch.manual_seed(0)
    net = build_net(group_config("model", "tiny"), group_config("planner", "interactive")).eval()
    batch = random_batch(1, (32, 88), (32, 32)).validate()
    gen = torch.Generator().manual_seed(0)
    with torch.no_grad():
        off = net(batch, generator=gen)
        net.set_inference(drivable_weight=2.0)
        on = net(batch, generator=torch.Generator().manual_seed(0))
    want = off.E_g + 2.0 * offroad_fraction(on.cand[:, 0], batch.hd_map[:, 0], net.bev_cfg.grid)
    torch.testing.assert_close(on.E_g, want)
