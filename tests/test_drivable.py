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


def test_margin_counts_a_waypoint_whose_side_leaves_the_road():
    # centre y = 1.0 lies on the road (D = 1); with h = 1.5 across a heading of 0 the left side
    # y = 2.5 is a cell centre off the road (D = 0), the right side y = -0.5 is on it
    along = _cand([[(0.5, 1.0)] * 4])
    torch.testing.assert_close(offroad_fraction(along, _road(), GRID), torch.tensor([[0.0]]))
    torch.testing.assert_close(
        offroad_fraction(along, _road(), GRID, margin=1.5), torch.tensor([[1.0]])
    )
    # heading +90 deg: "across" is along x, where the road goes on, so nothing is off
    across = along.clone()
    across[..., 2] = torch.pi / 2
    got = offroad_fraction(across, _road(), GRID, margin=1.5)
    torch.testing.assert_close(got, torch.tensor([[0.0]]), atol=1e-5, rtol=0)
    # h = 0.5 puts the side at y = 1.5, a drivable cell centre: still on the road
    torch.testing.assert_close(
        offroad_fraction(along, _road(), GRID, margin=0.5), torch.tensor([[0.0]])
    )


def test_margin_matches_a_loop_over_the_three_samples():
    torch.manual_seed(0)
    cand = torch.cat([torch.rand(2, 3, 5, 2) * 14 - 7, torch.rand(2, 3, 5, 1) * 6], -1)
    road = torch.rand(2, 16, 16)
    got = offroad_fraction(cand, road, GRID, margin=0.8)
    yaw = cand[..., 2:]
    side = 0.8 * torch.cat([-torch.sin(yaw), torch.cos(yaw)], -1)
    worst = None
    for off in (0.0, 1.0, -1.0):
        pts = torch.cat([cand[..., :2] + off * side, yaw], -1)
        one = offroad_fraction(pts.reshape(2, 15, 1, 3), road, GRID).reshape(2, 3, 5)
        worst = one if worst is None else torch.maximum(worst, one)
    inside = (cand[..., :2].abs() <= 8).all(-1).float()
    torch.testing.assert_close(got, (worst * inside).sum(-1) / inside.sum(-1).clamp_min(1))


def test_beyond_the_raster_the_route_lanes_are_the_road():
    # one lane along y = 0 from x = -8 to 60 (P = 69 points, 1 m apart); the grid ends at x = 8
    lane = torch.stack([torch.arange(-8.0, 61.0), torch.zeros(69)], -1)[None]
    cand = _cand(
        [
            [(0.5, 0.5), (20.0, 0.5), (40.0, 1.5), (70.0, 0.0)],  # beyond the lane's end: off
            [(0.5, 0.5), (20.0, 3.0), (40.0, -2.5), (50.0, 0.0)],  # 2 m < |y|: off, off, on
        ]
    )
    torch.testing.assert_close(offroad_fraction(cand, _road(), GRID), torch.tensor([[0.0, 0.0]]))
    torch.testing.assert_close(
        offroad_fraction(cand, _road(), GRID, route=lane, lane_width=4.0),
        torch.tensor([[1 / 4, 2 / 4]]),
    )
    # h = 1 (heading 0): the sides of (40, 1.5) at y = 2.5 leave the corridor too; (0.5, 0.5)
    # is in the raster, whose cells at y = -0.5 and 1.5 are drivable
    torch.testing.assert_close(
        offroad_fraction(cand, _road(), GRID, margin=1.0, route=lane, lane_width=4.0),
        torch.tensor([[2 / 4, 2 / 4]]),
    )
    # R lanes: the nearest counts; a second lane along y = 4 puts (20, 3) back on the road, and
    # with h = 1.5 its sides (y = 1.5 and 4.5) lie in one lane each: on the road between lanes
    two = torch.stack([lane[0], lane[0] + torch.tensor([0.0, 4.0])])[None]
    torch.testing.assert_close(
        offroad_fraction(cand, _road(), GRID, route=two, lane_width=4.0),
        torch.tensor([[1 / 4, 1 / 4]]),
    )
    between = _cand([[(20.0, 3.0)] * 4])
    torch.testing.assert_close(
        offroad_fraction(between, _road(), GRID, margin=1.5, route=two, lane_width=4.0),
        torch.tensor([[0.0]]),
    )
    torch.testing.assert_close(
        offroad_fraction(between, _road(), GRID, margin=1.5, route=lane, lane_width=4.0),
        torch.tensor([[1.0]]),
    )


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
    with pytest.raises(ValueError, match="drivable_margin"):
        e.set_margin(-0.5)
    with pytest.raises(ValueError, match="drivable_lane_width"):
        e.set_lane_width(-4.0)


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
        net.set_inference(drivable_margin=0.9, drivable_lane_width=4.0)
        lanes = net(batch, generator=torch.Generator().manual_seed(0))
    grid, hd = net.bev_cfg.grid, batch.hd_map[:, 0]
    want = off.E_g + 2.0 * offroad_fraction(on.cand[:, 0], hd, grid)
    torch.testing.assert_close(on.E_g, want)
    share = offroad_fraction(lanes.cand[:, 0], hd, grid, 0.9, batch.route, 4.0)
    torch.testing.assert_close(lanes.E_g, off.E_g + 2.0 * share)
    assert not torch.equal(share, offroad_fraction(lanes.cand[:, 0], hd, grid))
