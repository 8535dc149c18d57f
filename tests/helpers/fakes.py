"""A contract-valid random Batch for network tests (no world, no renderer)."""

from __future__ import annotations

import math

import torch

from inmp import PEDESTRIAN, VEHICLE
from inmp.core.sample import NUM_CAMERAS, Batch


def random_rig(B: int, H: int, W: int) -> tuple[torch.Tensor, torch.Tensor]:
    """nuScenes-like yaws, OpenCV camera axes, 1.5 m high; intrinsics for H x W."""
    yaws = [0.0, 55.0, -55.0, 180.0, 110.0, -110.0]
    K = torch.tensor(
        [
            [W / 2 / math.tan(math.radians(35)), 0, W / 2],
            [0, W / 2 / math.tan(math.radians(35)), H / 2],
            [0, 0, 1.0],
        ]
    )
    c2e = []
    for yd in yaws:
        y = math.radians(yd)
        fwd = torch.tensor([math.cos(y), math.sin(y), 0.0])
        left = torch.tensor([-math.sin(y), math.cos(y), 0.0])
        up = torch.tensor([0.0, 0.0, 1.0])
        R = torch.stack([-left, -up, fwd], 1)  # columns: camera x (right), y (down), z (fwd)
        T = torch.eye(4)
        T[:3, :3], T[:3, 3] = R, torch.tensor([0.0, 0.0, 1.5])
        c2e.append(T)
    return K.expand(B, NUM_CAMERAS, 3, 3).clone(), torch.stack(c2e).expand(B, -1, -1, -1).clone()


def random_batch(
    B: int,
    image_size,
    map_size,
    T: int = 5,
    N: int = 6,
    F: int = 8,
    M: int = 4,
    flow: bool = False,
    seed: int = 0,
) -> Batch:
    g = torch.Generator().manual_seed(seed)
    H, W = image_size
    intr, c2e = random_rig(B, H, W)
    poses = torch.eye(4).expand(B, T, 4, 4).clone()
    poses[:, :, 0, 3] = torch.linspace(-4 * 2.0, 0.0, T)  # driving forward at 4 m/s
    boxes = torch.zeros(B, N, 7)
    boxes[..., 0] = torch.rand(B, N, generator=g) * 30 - 10
    boxes[..., 1] = (torch.randint(0, 3, (B, N), generator=g) - 1) * 3.5
    boxes[..., 2], boxes[..., 3] = 1.9, 4.5
    boxes[..., 5] = 5 + torch.rand(B, N, generator=g) * 3
    cls = torch.full((B, N), VEHICLE)
    cls[:, -1] = PEDESTRIAN
    boxes[:, -1, 2:4] = 0.7
    valid = torch.ones(B, N, dtype=torch.bool)
    valid[:, -2] = False
    t = torch.arange(1, F + 1) * 0.5
    fut = torch.zeros(B, N, F, 3)
    fut[..., 0] = boxes[..., None, 0] + boxes[..., None, 5] * t
    fut[..., 1] = boxes[..., None, 1]
    past = torch.zeros(B, N, T, 3)
    past[..., 0] = boxes[..., None, 0] - boxes[..., None, 5] * torch.arange(T - 1, -1, -1) * 0.5
    past[..., 1] = boxes[..., None, 1]
    ego_fut = torch.zeros(B, F, 3)
    ego_fut[..., 0] = 4.0 * t
    route = torch.zeros(B, 2, 20, 2)  # two lanes: straight ahead and one lane to the left
    route[..., 0] = torch.arange(20) * 3.0
    route[:, 1, :, 1] = 3.5
    return Batch(
        images=torch.randint(0, 255, (B, T, NUM_CAMERAS, 3, H, W), generator=g, dtype=torch.uint8),
        intrinsics=intr,
        cam_to_ego=c2e,
        ego_past_poses=poses,
        hd_map=(torch.rand(B, M, *map_size, generator=g) > 0.5).float(),
        agent_boxes=boxes * valid[..., None],
        agent_cls=cls * valid,
        agent_valid=valid,
        agent_past=past,
        agent_past_valid=valid[..., None].expand(-1, -1, T).clone(),
        agent_future=fut,
        agent_future_valid=valid[..., None].expand(-1, -1, F).clone(),
        ego_past=torch.zeros(B, T, 3),
        ego_future=ego_fut,
        ego_speed=torch.full((B,), 4.0),
        ego_size=torch.tensor([1.9, 4.5]).expand(B, 2).clone(),
        route=route,
        command=torch.zeros(B, dtype=torch.int64),
        flow=torch.randn(B, T, NUM_CAMERAS, 2, H, W, generator=g) if flow else None,
        meta=[{"source": "fake"}] * B,
    )
