"""Depth supervision targets (inmp.losses.depth): rays against the ground and boxes, by hand."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from inmp import PEDESTRIAN, VEHICLE
from inmp.losses.depth import VEHICLE_HEIGHT, camera_rays, depth_bin_targets, l_depth, ray_depth

# A forward camera 1.2 m above the ego origin: OpenCV axes (x right, y down, z forward) ->
# ego (x forward, y left, z up).
CAM_H = 1.2
R_CAM = torch.tensor([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]], dtype=torch.float64)


def _rig(yaw: float = 0.0) -> tuple[torch.Tensor, torch.Tensor]:
    K = torch.tensor([[100.0, 0.0, 50.0], [0.0, 100.0, 25.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
    c, s = math.cos(yaw), math.sin(yaw)
    Rz = torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
    T = torch.eye(4, dtype=torch.float64)
    T[:3, :3] = Rz @ R_CAM
    T[2, 3] = CAM_H
    return K[None, None], T[None, None]


def _depth(
    uv: list[tuple[float, float]], boxes: list[list[float]], cls: list[int], yaw: float = 0.0
):
    K, T = _rig(yaw)
    origin, direction = camera_rays(torch.tensor(uv, dtype=torch.float64)[None], K, T)
    b = torch.tensor(boxes, dtype=torch.float64).reshape(1, -1, 7)
    return ray_depth(
        origin,
        direction,
        b,
        torch.tensor([cls]).reshape(1, -1),
        torch.ones(1, b.shape[1], dtype=torch.bool),
    )[0, 0, 0]


def test_ground_depth_is_height_over_slope() -> None:
    # pixel row v below the centre (25) looks down at angle atan((v - 25) / f)
    d = _depth([(50.0, 35.0), (50.0, 45.0), (50.0, 25.0), (50.0, 10.0)], [], [])
    assert d[0].item() == pytest.approx(CAM_H * 100.0 / 10.0)
    assert d[1].item() == pytest.approx(CAM_H * 100.0 / 20.0)
    assert math.isinf(d[2].item()) and math.isinf(d[3].item())  # horizon and sky


def test_box_in_front_occludes_the_ground() -> None:
    # a 4 m long car whose rear face is at x = 10 m: the centre ray (horizon) hits it at 10 m;
    # a ray looking down at the ground 15 m ahead hits the rear face first
    car = [12.0, 0.0, 1.8, 4.0, 0.0, 0.0, 0.0]
    d = _depth([(50.0, 25.0), (50.0, 35.0), (50.0, 5.0)], [car], [VEHICLE])
    assert d[0].item() == pytest.approx(10.0)
    assert d[1].item() == pytest.approx(10.0)
    # looking up 0.2 rad: at 10 m the ray is at z = 1.5 + 2.0 > VEHICLE_HEIGHT: over the car
    assert 10.0 * 0.2 + CAM_H > VEHICLE_HEIGHT and math.isinf(d[2].item())


def test_box_yaw_and_camera_yaw_and_pedestrian_height() -> None:
    # a car turned 90 degrees 10 m ahead (its side faces us: half width 0.9 -> face at 9.1 m)
    car = [10.0, 0.0, 1.8, 4.0, math.pi / 2, 0.0, 0.0]
    assert _depth([(50.0, 25.0)], [car], [VEHICLE])[0].item() == pytest.approx(10.0 - 0.9)
    # the same camera turned left 90 degrees sees a box placed on the ego's left
    left = [0.0, 8.0, 1.8, 4.0, 0.0, 0.0, 0.0]
    assert _depth([(50.0, 25.0)], [left], [VEHICLE], yaw=math.pi / 2)[0].item() == pytest.approx(
        8.0 - 0.9
    )
    # a ray passing 1.6 m above the ground at 6 m misses a car (1.5 m) but hits a pedestrian
    # (1.75 m)
    v = 25.0 - 100.0 * (1.6 - CAM_H) / 6.0  # image v grows downwards
    ped = [6.25, 0.0, 0.5, 0.5, 0.0, 0.0, 0.0]
    assert _depth([(50.0, v)], [ped], [PEDESTRIAN])[0].item() == pytest.approx(6.0, abs=1e-6)
    assert math.isinf(_depth([(50.0, v)], [ped], [VEHICLE])[0].item())


def test_box_behind_the_camera_and_invalid_boxes_are_ignored() -> None:
    behind = [-10.0, 0.0, 1.8, 4.0, 0.0, 0.0, 0.0]
    d = _depth([(50.0, 35.0)], [behind], [VEHICLE])
    assert d[0].item() == pytest.approx(CAM_H * 10.0)
    K, T = _rig()
    origin, direction = camera_rays(torch.tensor([[[50.0, 25.0]]], dtype=torch.float64), K, T)
    car = torch.tensor([[[12.0, 0.0, 1.8, 4.0, 0.0, 0.0, 0.0]]], dtype=torch.float64)
    out = ray_depth(origin, direction, car, torch.tensor([[VEHICLE]]), torch.tensor([[False]]))
    assert math.isinf(out.item())


def test_bins_and_loss() -> None:
    bins = torch.arange(2.0, 34.0, 1.0, dtype=torch.float64)
    d = torch.tensor([2.0, 2.4, 2.6, 33.0, 33.6, 1.4, float("inf")])
    assert depth_bin_targets(d, bins).tolist() == [0, 0, 1, 31, -1, -1, -1]
    # CE against a brute-force log-softmax, cells without a target ignored
    torch.manual_seed(0)
    logits = torch.randn(1, 2, 5, 1, 3)
    target = torch.tensor([[[[0, 4, -1]], [[-1, -1, 2]]]])
    ref = np.mean(
        [
            -torch.log_softmax(logits[0, c, :, 0, j], 0)[t].item()
            for c, j, t in ((0, 0, 0), (0, 1, 4), (1, 2, 2))
        ]
    )
    assert l_depth(logits, target).item() == pytest.approx(ref, rel=1e-6)
    assert l_depth(logits, torch.full_like(target, -1)).item() == 0.0
    with pytest.raises(ValueError, match="depth_logits"):
        l_depth(logits[:, :, :, 0], target)
