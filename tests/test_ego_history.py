"""E_h, the learned energy of the SDV's candidates given its past (inmp.model.ego_history)."""

from __future__ import annotations

import pytest
import torch

from inmp.model.ego_history import EgoHistoryEnergy, cv_offsets
from tests.helpers.student_terms import (
    assert_adds_to_the_sdv_unary_only,
    assert_student_only,
    ranks_after_training,
)

F, PAST, DT = 4, 3, 0.5


def _accelerating(a: float, v0: float, t: torch.Tensor) -> torch.Tensor:
    """Poses [S, 3] along x at times t of a car at speed v0 at t = 0 and constant acceleration a."""
    x = v0 * t + 0.5 * a * t**2
    return torch.stack([x, torch.zeros_like(x), torch.zeros_like(x)], -1)


def test_cv_offsets_are_the_lead_over_constant_velocity():
    t = torch.tensor([-1.0, -0.5, 0.0, 0.5, 1.0])
    pose = _accelerating(2.0, 10.0, t)
    pose[:, 1], pose[:, 2] = 0.4, 0.02
    got = cv_offsets(pose, torch.tensor(10.0), t, (5.0, 2.0, 0.2))
    want = torch.stack([t**2 / 5.0, torch.full_like(t, 0.2), torch.full_like(t, 0.1)], -1)
    assert torch.allclose(got, want, atol=1e-6)


def test_untrained_e_h_is_zero_and_a_trained_one_reads_the_past():
    torch.manual_seed(0)
    eh = EgoHistoryEnergy(F, PAST, DT, hidden=8)
    cand = torch.randn(2, 5, F, 3)
    past = torch.randn(2, PAST, 3)
    speed = torch.tensor([10.0, 12.0])
    assert torch.equal(eh(cand, past, speed), torch.zeros(2, 5))
    torch.nn.init.normal_(eh.mlp[-1].weight)
    e = eh(cand, past, speed)
    assert e.shape == (2, 5) and e.abs().min() > 0
    other = past.clone()
    other[1, 0, 0] -= 3.0  # sample 1 was slower 1 s ago
    e2 = eh(cand, other, speed)
    assert torch.equal(e2[0], e[0]) and not torch.allclose(e2[1], e[1])
    with pytest.raises(ValueError, match="ego_past"):
        eh(cand, past[:, 1:], speed)


def test_e_h_without_lateral_reads_the_speed_history_alone():
    """lateral=False: a past or candidate that differs only across the heading or in yaw gives
    the same energy, one that differs along it does not; the init equals the full E_h's."""
    torch.manual_seed(0)
    full = EgoHistoryEnergy(F, PAST, DT, hidden=8)
    torch.manual_seed(0)
    lon = EgoHistoryEnergy(F, PAST, DT, hidden=8, lateral=False)
    pairs = zip(full.state_dict().values(), lon.state_dict().values())
    assert all(torch.equal(a, b) for a, b in pairs)
    torch.nn.init.normal_(lon.mlp[-1].weight)
    cand, past, speed = torch.randn(1, 3, F, 3), torch.randn(1, PAST, 3), torch.tensor([10.0])
    e = lon(cand, past, speed)
    side = past.clone()
    side[..., 1:] += torch.tensor([1.5, 0.3])
    turned = cand.clone()
    turned[..., 1:] -= torch.tensor([2.0, 0.1])
    assert torch.equal(lon(cand, side, speed), e) and torch.equal(lon(turned, past, speed), e)
    slower = past.clone()
    slower[:, 0, 0] -= 3.0
    assert not torch.allclose(lon(cand, slower, speed), e)
    ref = lon.mlp(
        torch.cat(
            [
                (cv_offsets(cand, speed[:, None], lon.t_future, lon.scales) * lon.keep).flatten(-2),
                (cv_offsets(past, speed, lon.t_past, lon.scales) * lon.keep)
                .flatten(-2)[:, None]
                .expand(1, 3, -1),
            ],
            -1,
        )
    )[..., 0]
    assert torch.equal(ref, e) and torch.equal(lon.keep, torch.tensor([1.0, 0.0, 0.0]))


def test_l_p_teaches_e_h_to_go_on_as_the_past_went():
    """Two samples at 10 m/s now, one braking for the last second, one accelerating; the same
    three SDV candidates (-2 / 0 / +2 m/s^2) and a flat E_a: only E_h can fit the expert going
    on as it went (targets: the braking candidate, the accelerating one)."""
    tf = torch.arange(1, F + 1) * DT
    tp = (torch.arange(PAST) - (PAST - 1)) * DT
    cand = torch.stack([_accelerating(a, 10.0, tf) for a in (-2.0, 0.0, 2.0)])
    cand = torch.stack([cand, cand])  # [2, 3, F, 3]
    past = torch.stack([_accelerating(-2.0, 10.0, tp), _accelerating(2.0, 10.0, tp)])
    speed = torch.tensor([10.0, 10.0])
    target = torch.tensor([[0], [2]])
    torch.manual_seed(0)
    eh = EgoHistoryEnergy(F, PAST, DT, hidden=16)
    marg = ranks_after_training(lambda: eh(cand, past, speed), eh.parameters(), target)
    assert marg[0, 0, 0] > 0.9 and marg[1, 0, 2] > 0.9


def test_a_tiny_net_adds_e_h_to_the_sdv_unary_only():
    assert_adds_to_the_sdv_unary_only(
        "ego_history", "E_h", lambda net, out, b: net.E_h(out.cand[:, 0], b.ego_past, b.ego_speed)
    )


def test_e_h_is_the_students_alone_and_a_bad_config_names_the_field(tmp_path):
    assert_student_only(tmp_path, "ego_history")
