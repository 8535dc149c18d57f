"""Temporal fusion (paper §3.1, last paragraph): past BEV maps F_t + map features F_m -> F_b.

Each past frame's map F_t lives in the ego frame at time t. It is warped into the t0 frame with
``ego_past_poses`` (frame t -> frame t0, as FIERY: ``affine_grid`` + ``grid_sample``), the T
warped maps are concatenated with F_m (the map backbone's output) and convolved into the BEV
feature map F_b [B, bev_ch, X, Y] used by detection (§3.2) and planning (§3.3).

``frames`` (beyond the paper) picks which stacks the fusion sees: ``world`` the warped maps
(the static world aligned, FIERY's); ``ego`` the maps as they are, each in its own ego frame
(whatever moves with the SDV stays in place, so a car's motion *relative to the SDV* falls
inside the convs' few-cell field while its motion over the ground does not); ``both``.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from inmp.core.grid import BevGrid


def _metric_to_normalised(grid: BevGrid, like: torch.Tensor) -> torch.Tensor:
    """3x3 map from homogeneous metric (x, y, 1) to grid_sample's (w, h, 1) = (y_n, x_n, 1)."""
    sx = 2.0 / (grid.x_max - grid.x_min)
    sy = 2.0 / (grid.y_max - grid.y_min)
    return like.new_tensor(
        [[0.0, sy, -grid.y_min * sy - 1.0], [sx, 0.0, -grid.x_min * sx - 1.0], [0.0, 0.0, 1.0]]
    )


def warp_theta(poses: torch.Tensor, grid: BevGrid) -> torch.Tensor:
    """affine_grid matrices that resample maps of frame t onto the t0 grid.

    poses [N, 4, 4] (frame t -> frame t0; only the planar part x, y, yaw is used) -> theta
    [N, 2, 3]. An output cell at t0-frame point p reads the input at ``pose^-1 p``.
    """
    planar = torch.zeros(poses.shape[0], 3, 3, dtype=poses.dtype, device=poses.device)
    planar[:, :2, :2] = poses[:, :2, :2]
    planar[:, :2, 2] = poses[:, :2, 3]
    planar[:, 2, 2] = 1.0
    n = _metric_to_normalised(grid, poses)
    return (n @ torch.linalg.inv(planar) @ torch.linalg.inv(n))[:, :2]


def warp_to_t0(maps: torch.Tensor, poses: torch.Tensor, grid: BevGrid) -> torch.Tensor:
    """Warp BEV maps [N, C, X, Y] of frame t into frame t0 with poses [N, 4, 4] (t -> t0).

    Cells that see outside the frame-t grid become 0. With identity poses this is the identity.
    """
    theta = warp_theta(poses.to(torch.float32), grid).to(maps.dtype)
    sampling = F.affine_grid(theta, list(maps.shape), align_corners=False)
    return F.grid_sample(maps, sampling, mode="bilinear", padding_mode="zeros", align_corners=False)


TEMPORAL_FRAMES = ("world", "ego", "both")


class TemporalFusion(nn.Module):
    """[F_t (warped) for all T frames, F_m] -> F_b.

    forward(bev [B, T, Cl, X, Y], ego_past_poses [B, T, 4, 4], map_feat [B, Cm, X, Y])
        -> F_b [B, out_ch, X, Y].
    A 1x1 conv first shrinks T*Cl + Cm channels so the 3x3 convs (one per ``dilations`` entry,
    dilated by it) run at out_ch on the full grid. Their receptive field, 1 + 2 sum(dilations)
    cells, bounds how far back a cell sees a car's earlier frames: with (1, 1) it is 5 cells, so
    at 1 m cells and 0.5 s between frames a car faster than ~5 m/s has left it.
    """

    def __init__(
        self,
        grid: BevGrid,
        lifted_ch: int,
        num_past: int,
        map_ch: int,
        out_ch: int,
        dilations: tuple[int, ...] = (1, 1),
        frames: str = "world",
    ) -> None:
        super().__init__()
        if frames not in TEMPORAL_FRAMES:
            raise ValueError(f"model.bev.temporal_frames={frames!r}: one of {TEMPORAL_FRAMES}")
        self.grid, self.frames = grid, frames
        self.lifted_ch, self.num_past, self.map_ch = lifted_ch, num_past, map_ch
        cin = lifted_ch * num_past * self.num_stacks + map_ch
        layers: list[nn.Module] = [nn.Conv2d(cin, out_ch, 1, bias=False), nn.BatchNorm2d(out_ch)]
        for d in dilations:
            layers += [
                nn.ReLU(inplace=True),
                nn.Conv2d(out_ch, out_ch, 3, padding=d, dilation=d, bias=False),
                nn.BatchNorm2d(out_ch),
            ]
        self.net = nn.Sequential(*layers)

    @property
    def num_stacks(self) -> int:
        return 2 if self.frames == "both" else 1

    def input_index(self, wider: "TemporalFusion") -> torch.Tensor:
        """Where this fusion's input channels sit among ``wider``'s: the teacher's frames lift
        [f, f'] (f first), so Cl' >= Cl channels each, in the same stacks and F_m.

        -> [cin] long indices into wider's cin' input channels (the student's 1x1 conv weight
        is the teacher's at these columns: the teacher's response with f' = 0)."""
        mine = (self.frames, self.num_past, self.map_ch)
        theirs = (wider.frames, wider.num_past, wider.map_ch)
        if mine != theirs or wider.lifted_ch < self.lifted_ch:
            raise ValueError(
                f"temporal fusion: (frames, T, map_ch) {mine} and {self.lifted_ch} lifted "
                f"channels cannot be taken from {theirs} and {wider.lifted_ch}"
            )
        T, Cl, Cw = self.num_past, self.lifted_ch, wider.lifted_ch
        idx = [
            (s * T + t) * Cw + c
            for s in range(self.num_stacks)
            for t in range(T)
            for c in range(Cl)
        ]
        idx += [self.num_stacks * T * Cw + m for m in range(self.map_ch)]
        return torch.tensor(idx, dtype=torch.long)

    def forward(
        self, bev: torch.Tensor, ego_past_poses: torch.Tensor, map_feat: torch.Tensor
    ) -> torch.Tensor:
        B, T, Cl, X, Y = bev.shape
        stacks = []
        if self.frames in ("world", "both"):
            warped = warp_to_t0(
                bev.reshape(B * T, Cl, X, Y), ego_past_poses.reshape(B * T, 4, 4), self.grid
            )
            stacks.append(warped.view(B, T * Cl, X, Y))
        if self.frames in ("ego", "both"):
            stacks.append(bev.reshape(B, T * Cl, X, Y))
        return self.net(torch.cat([*stacks, map_feat], 1))
