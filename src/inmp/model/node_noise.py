"""State noise on the teacher-forced actor nodes of training (beyond the paper).

L_P trains E_a on nodes whose present state (x, y, yaw, speed) is the GT's, but at inference
the actors are detections: main job U's matched vehicles are off by ~0.9 m along their heading,
0.2 m across, 0.04 rad and 1.2 m/s (robust std over 452 val matches at 2 m), and its matched
prediction (5.48 m) was worse than the constant-velocity extrapolation of the same detections
(5.22 m), while with GT actors it beat CV from GT (2.63 vs 2.81 m). E_a never saw a node whose
candidates are centred on a wrong state, so it never learned to correct one.

``perturb_actor_nodes`` draws, per valid actor node and with probability ``prob``, Gaussian
noise of std ``std = (lon, lat, yaw, speed)`` (lon / lat in the node's own heading frame, as the
detector errs) and moves the node's state by it; the GT future stays, so the distance-aware L_P
targets rank the candidates sampled around the noisy state by how close they come to the truth.
Node 0 (the SDV, whose state is exact at inference too) and the nodes' sizes are never changed.

Off by default (``loss.node_noise`` zeros): with U's fitted stds at probability 0.5 and E_a's
node features (``model.unary.node_feature``), the teacher's mean predictions stayed where they
were and its most likely candidates moved away (GT actors 2.86 -> 4.66 m on the whole val
split): E_a learned to hedge over the state, which flattens the marginals (docs/results.md).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import TYPE_CHECKING

import torch

if TYPE_CHECKING:  # losses.config imports check_noise; the network need not load for it
    from inmp.model.inmp import Nodes


def check_noise(std: Sequence[float], prob: float) -> None:
    """One ValueError naming ``loss.node_noise`` / ``loss.node_noise_prob`` if they are bad."""
    if len(std) != 4 or any(not float(s) >= 0 for s in std):
        raise ValueError(
            f"loss.node_noise={list(std)} must be 4 stds >= 0: [lon m, lat m, yaw rad, "
            "speed m/s] (e.g. [0.9, 0.2, 0.04, 1.2]; [0, 0, 0, 0] switches it off)"
        )
    if not 0.0 <= float(prob) <= 1.0:
        raise ValueError(f"loss.node_noise_prob={prob} must be in [0, 1]")


def state_noise(
    shape: tuple[int, int],
    std: Sequence[float],
    prob: float,
    generators: Sequence[torch.Generator],
) -> torch.Tensor:
    """Noise [B, N, 4] (lon, lat, yaw, speed) for N actors per sample, sample b drawn from
    ``generators[b]`` (so a sample's noise does not depend on its batch), zero where a node's
    Bernoulli(prob) draw says clean."""
    B, N = shape
    if len(generators) != B:
        raise ValueError(f"state_noise: {len(generators)} generators for a batch of {B}")
    s = torch.tensor([float(x) for x in std], dtype=torch.float64)
    rows = []
    for g in generators:
        n = torch.randn(N, 4, generator=g, dtype=torch.float64, device=g.device).cpu()
        keep = torch.rand(N, 1, generator=g, dtype=torch.float64, device=g.device).cpu() < prob
        rows.append(n * s * keep)
    return torch.stack(rows)


def perturb_actor_nodes(
    nodes: Nodes, std: Sequence[float], prob: float, generators: Sequence[torch.Generator]
) -> Nodes:
    """``nodes`` with every valid actor's state moved by ``state_noise`` (module docstring);
    the same object when the noise is off (all stds 0 or prob 0)."""
    check_noise(std, prob)
    if prob == 0 or not any(float(s) > 0 for s in std):
        return nodes
    state = nodes.state  # [B, V, 4]
    B, V, _ = state.shape
    n = state_noise((B, V - 1), std, prob, generators).to(state.device, state.dtype)
    n = n * nodes.valid[:, 1:, None].to(state.dtype)
    yaw = state[:, 1:, 2]
    c, s = torch.cos(yaw), torch.sin(yaw)
    lon, lat = n[..., 0], n[..., 1]
    actors = torch.stack(
        [
            state[:, 1:, 0] + c * lon - s * lat,
            state[:, 1:, 1] + s * lon + c * lat,
            yaw + n[..., 2],
            (state[:, 1:, 3] + n[..., 3]).clamp_min(0.0),
        ],
        -1,
    )
    return dataclasses.replace(nodes, state=torch.cat([state[:, :1], actors], 1))


__all__ = ["check_noise", "perturb_actor_nodes", "state_noise"]
