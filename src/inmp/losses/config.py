"""The ``loss`` config group (``conf/loss/*.yaml``): weights and switches of L^T and L^S.

L^T = lambda_o (L_OC + L_OR) + lambda_p L_P (+ lambda_depth L_DEPTH + lambda_occ L_OCC, beyond
the paper);
L^S = L^T + lambda_d (lambda_do (L_DOC + L_DOR) + lambda_dp L_DP + lambda_df L_DF) (paper §3.5).
The fields are the schema of the group (``inmp.jobs.schema``): every one is required.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass

from inmp.core.fields import from_node
from inmp.model.node_noise import check_noise

CLS_LOSSES = ("focal", "hard_negative")
P_TARGETS = ("hard", "soft")


@dataclass(frozen=True)
class LossConfig:
    """One training objective.

    lambda_o, lambda_p: weights of L_O (L_OC + L_OR, §3.2) and L_P (eq. 14).
    lambda_d: weight of the distillation sum; lambda_do, lambda_dp, lambda_df: its terms (§3.4).
    do, dp, df: L_DO, L_DP, L_DF on (the student only; ``distill=`` sets them).
    p_target: L_P's target: ``hard`` (the paper's: the GT candidate, its neighbourhood U
        excluded) or ``soft`` (softmax(-D(tau, tau_hat) / p_temperature) over the sampled
        candidates, no GT inserted). p_temperature in metres.
    p_ego_weight: the SDV's node term of L_P counts as that many actors' (1: the paper's mean
        over nodes; beyond the paper, ``inmp.losses.planning``).
    lambda_depth: L_DEPTH (BEVDepth-style depth supervision of the lift), 0 switches it off.
    lambda_occ: L_OCC (dense BEV occupancy + velocity, ``inmp.losses.occupancy``; needs
        ``model.occupancy_hidden`` > 0), 0 switches it off.
    cls_loss: L_OC as ``focal`` (every anchor; focal_gamma, focal_alpha) or ``hard_negative``
        (SSD mining, neg_pos_ratio negatives per positive).
    distill_temperature: of L_DOC's soft labels.
    node_noise, node_noise_prob: stds (lon m, lat m, yaw rad, speed m/s) of the state noise on
        the teacher-forced actor nodes, each node noised with probability node_noise_prob
        (``inmp.model.node_noise``, beyond the paper; zeros: the GT state, as the paper).
    """

    lambda_o: float
    lambda_p: float
    lambda_d: float
    do: bool
    dp: bool
    df: bool
    lambda_do: float
    lambda_dp: float
    lambda_df: float
    p_target: str
    p_temperature: float
    p_ego_weight: float
    lambda_depth: float
    lambda_occ: float
    cls_loss: str
    focal_gamma: float
    focal_alpha: float
    neg_pos_ratio: float
    distill_temperature: float
    node_noise: tuple[float, float, float, float]
    node_noise_prob: float

    def __post_init__(self) -> None:
        if self.cls_loss not in CLS_LOSSES:
            raise ValueError(f"loss.cls_loss={self.cls_loss!r}: one of {CLS_LOSSES}")
        if self.p_target not in P_TARGETS:
            raise ValueError(f"loss.p_target={self.p_target!r}: one of {P_TARGETS}")
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if f.name.startswith("lambda_") and not v >= 0:
                raise ValueError(f"loss.{f.name}={v}: a weight must be >= 0")
        check_noise(self.node_noise, self.node_noise_prob)
        for name in ("p_temperature", "p_ego_weight", "distill_temperature", "neg_pos_ratio"):
            if not getattr(self, name) > 0:
                raise ValueError(f"loss.{name}={getattr(self, name)} must be > 0")

    @classmethod
    def of(cls, node: Mapping) -> LossConfig:
        """From the group's node (every field, nothing else: a ValueError names the others)."""
        return from_node(cls, node, "loss", "conf/loss/default.yaml")
