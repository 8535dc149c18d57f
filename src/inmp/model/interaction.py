"""E_x, a learned SDV-actor interaction energy (beyond the paper, beside E_s of §3.3).

The paper's pairwise term E_s is a fixed-form safety cost with two learnable weights: it is
zero unless two footprints come within d_safe. Nothing in the joint then tells the SDV to keep
a headway behind a car it follows, to line up with a slot in the main lane, or to wait for a
car beside the ramp's end; E_a sees F_b only under the SDV's own path. Measured on main job Z:
the expert's brakes (60 of 380 val windows) make 1.9 m of the 5.3 m plan L2 @4 s.

E_x(tau_0, tau_i) = m(tau_0, tau_i) * MLP(phi(tau_0, tau_i)) for each SDV candidate tau_0 and
each candidate tau_i of actor i, with phi per future step f the actor's waypoint in the SDV
waypoint's frame (along / across its heading, / lon_scale and / lat_scale, clipped to +-3)
and their speed difference along that heading (/ speed_scale), plus a pedestrian flag; m = 1
where the two come within ``reach`` metres at some step, else 0 (a far actor adds nothing).
The MLP's last layer starts at zero, so an untrained E_x is the paper's joint. E_x joins E_s in
the pairwise energies of LBP and in the planner's expected actor cost; actor-actor pairs get
none (their E_s stays the paper's).
"""

from __future__ import annotations

import torch
from torch import nn

from inmp import PEDESTRIAN
from inmp.model.energy import waypoint_speed

CLIP = 3.0


def zero_energy_mlp(cin: int, hidden: int) -> nn.Sequential:
    """cin -> hidden -> hidden -> 1 (ReLU) whose last layer starts at zero: a learned energy term
    that adds nothing until trained (E_x, E_h)."""
    mlp = nn.Sequential(
        nn.Linear(cin, hidden),
        nn.ReLU(inplace=True),
        nn.Linear(hidden, hidden),
        nn.ReLU(inplace=True),
        nn.Linear(hidden, 1),
    )
    nn.init.zeros_(mlp[-1].weight)
    nn.init.zeros_(mlp[-1].bias)
    return mlp


class InteractionEnergy(nn.Module):
    """E_x: cand [B, V, K, F, 3], valid [B, V], cls [B, V] -> [B, V, V, K, K], nonzero only at
    [:, 0, i] (SDV candidate, actor candidate) and its transpose [:, i, 0]. ``F``: the
    candidates' future steps; ``hidden``: the MLP's width (``model.interaction.hidden``; the net
    builds no E_x at 0)."""

    def __init__(
        self,
        F: int,
        hidden: int = 0,
        reach: float = 25.0,
        lon_scale: float = 20.0,
        lat_scale: float = 4.0,
        speed_scale: float = 10.0,
    ) -> None:
        super().__init__()
        if hidden < 1 or reach <= 0 or min(lon_scale, lat_scale, speed_scale) <= 0:
            raise ValueError(
                "InteractionEnergy: model.interaction needs hidden >= 1 (0 turns E_x off), "
                f"reach > 0 and positive scales; got hidden={hidden}, reach={reach}, "
                f"scales=({lon_scale}, {lat_scale}, {speed_scale})"
            )
        self.F, self.reach = F, float(reach)
        self.scales = (lon_scale, lat_scale, speed_scale)
        self.mlp = zero_energy_mlp(3 * F + 1, hidden)

    def features(
        self, cand: torch.Tensor, cls: torch.Tensor, dt: float
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """phi [B, N, K, K, 3F + 1] (SDV candidate a, actor candidate c) and the squared minimum
        centre distance over the steps [B, N, K, K]."""
        ego, act = cand[:, 0], cand[:, 1:]  # [B, K, F, 3], [B, N, K, F, 3]
        v0, v = waypoint_speed(ego, dt), waypoint_speed(act, dt)  # [B, K, F], [B, N, K, F]
        c, s = torch.cos(ego[..., 2]), torch.sin(ego[..., 2])  # [B, K, F]
        d = act[:, :, None, :, :, :2] - ego[:, None, :, None, :, :2]  # [B, N, Ka, Kc, F, 2]
        c_, s_ = c[:, None, :, None], s[:, None, :, None]
        lon = d[..., 0] * c_ + d[..., 1] * s_
        lat = -d[..., 0] * s_ + d[..., 1] * c_
        rel_yaw = act[:, :, None, :, :, 2] - ego[:, None, :, None, :, 2]
        dv = v[:, :, None] * torch.cos(rel_yaw) - v0[:, None, :, None]
        lon_s, lat_s, v_s = self.scales
        per_step = torch.stack(
            [(lon / lon_s).clamp(-CLIP, CLIP), (lat / lat_s).clamp(-CLIP, CLIP), dv / v_s], -1
        )  # [B, N, Ka, Kc, F, 3]
        ped = (cls[:, 1:] == PEDESTRIAN).to(cand.dtype)[:, :, None, None, None]
        ped = ped.expand(*per_step.shape[:4], 1)
        phi = torch.cat([per_step.flatten(-2), ped], -1)
        return phi, (lon**2 + lat**2).amin(-1)

    def forward(
        self, cand: torch.Tensor, valid: torch.Tensor, cls: torch.Tensor, dt: float
    ) -> torch.Tensor:
        """cand [B, V, K, F, 3], valid [B, V] bool, cls [B, V], dt the step (s) -> E_x."""
        B, V, K, F, _ = cand.shape
        if F != self.F or valid.shape != (B, V):
            raise ValueError(
                f"InteractionEnergy: built for F = {self.F} steps; got cand {tuple(cand.shape)}, "
                f"valid {tuple(valid.shape)}"
            )
        with torch.no_grad():
            phi, d2 = self.features(cand, cls, dt)
            near = (d2 < self.reach**2) & valid[:, 1:, None, None]  # [B, N, K, K]
        x = self.mlp(phi.to(self.mlp[0].weight.dtype))[..., 0] * near  # [B, N, K, K]
        out = x.new_zeros(B, V, V, K, K)
        out[:, 0, 1:] = x
        out[:, 1:, 0] = x.transpose(-1, -2)
        return out
