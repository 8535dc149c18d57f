"""E_h, a learned energy of the SDV's candidates given its own past (beyond the paper).

E_a sees the SDV's present speed but not how it got there, while the expert's next 4 s follow its
last 2 s (IDM is smooth: a car that started to brake goes on braking). An ego-status MLP on the
past 5 poses alone, trained 5000 steps, reaches plan L2 @4 s 4.28 m on the val split against
5.33 m for main job Z (docs/results.md), so that history carries what the plan misses.

E_h(tau_0) = MLP([phi(tau_0), psi(past)]) is added to E_a of the SDV (node 0): phi, per future
step, the candidate's lead over the constant-velocity extrapolation of the present speed, its
lateral offset and heading change (each / its scale); psi, per past frame (oldest first, dt
apart), the same three of the SDV's past pose against the constant-velocity extrapolation
backwards, i.e. its speed and turn history. The MLP's last layer starts at zero, so an untrained
E_h is the paper's E_a.

``lateral=False`` zeroes the offset and heading features of both (the MLP keeps its input width,
so its initialisation is that of the full E_h): E_h then reads the speed history alone. Measured
on main job Z's teacher (docs/results.md): the full history buys 0.40 m of plan L2 and costs 22.5
points of closed-loop SR, all off road (the SDV goes on turning as it turned); the speed history
alone buys 0.32 m and holds the default merge; at 32 cars it loses 25 points on one seed set,
about what another student seed of the same recipe loses there.
"""

from __future__ import annotations

import torch
from torch import nn

from inmp.model.energy import cv_offsets
from inmp.model.interaction import zero_energy_mlp

__all__ = ["EgoHistoryEnergy", "cv_offsets"]


class EgoHistoryEnergy(nn.Module):
    """E_h: SDV candidates [B, K, F, 3], past poses [B, T, 3], speed [B] -> [B, K].

    ``F`` future steps and ``T`` past frames, both ``dt`` apart (2 Hz in the embedded world and
    nuScenes); ``hidden``: the MLP's width (``model.ego_history.hidden``; the net builds no E_h
    at 0); ``lon_scale`` / ``lat_scale`` / ``yaw_scale``: the features' units (m, m, rad);
    ``lateral``: whether E_h reads the lateral and heading features (False: speed history only)."""

    def __init__(
        self,
        F: int,
        T: int,
        dt: float,
        hidden: int = 0,
        lon_scale: float = 5.0,
        lat_scale: float = 2.0,
        yaw_scale: float = 0.2,
        lateral: bool = True,
    ) -> None:
        super().__init__()
        if hidden < 1 or min(lon_scale, lat_scale, yaw_scale) <= 0:
            raise ValueError(
                "EgoHistoryEnergy: model.ego_history needs hidden >= 1 (0 turns E_h off) and "
                f"positive scales; got hidden={hidden}, scales=({lon_scale}, {lat_scale}, "
                f"{yaw_scale})"
            )
        self.F, self.T, self.scales = F, T, (lon_scale, lat_scale, yaw_scale)
        self.register_buffer("t_future", torch.arange(1, F + 1) * float(dt), persistent=False)
        keep = torch.tensor([1.0, float(lateral), float(lateral)])
        self.register_buffer("keep", keep, persistent=False)
        self.register_buffer("t_past", (torch.arange(T) - (T - 1)) * float(dt), persistent=False)
        self.mlp = zero_energy_mlp(3 * (F + T), hidden)

    def forward(self, cand: torch.Tensor, past: torch.Tensor, speed: torch.Tensor) -> torch.Tensor:
        return self.mlp(self.inputs(cand, past, speed))[..., 0]

    def inputs(self, cand: torch.Tensor, past: torch.Tensor, speed: torch.Tensor) -> torch.Tensor:
        """The MLP's input [B, K, 3 (F + T)] (the module docstring's phi and psi)."""
        B, K, F, _ = cand.shape
        if F != self.F or past.shape != (B, self.T, 3) or speed.shape != (B,):
            raise ValueError(
                f"EgoHistoryEnergy: built for F = {self.F}, T = {self.T}; got cand "
                f"{tuple(cand.shape)}, ego_past {tuple(past.shape)}, ego_speed {tuple(speed.shape)}"
            )
        dtype = self.mlp[0].weight.dtype
        phi = cv_offsets(cand.to(dtype), speed[:, None].to(dtype), self.t_future, self.scales)
        psi = cv_offsets(past.to(dtype), speed.to(dtype), self.t_past, self.scales)
        phi, psi = phi * self.keep.to(dtype), psi * self.keep.to(dtype)
        return torch.cat([phi.flatten(-2), psi.flatten(-2)[:, None].expand(B, K, -1)], -1)
