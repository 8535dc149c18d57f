"""Trajectory-prediction metrics on correctly detected agents (paper §4.2, Table 2).

- L2 at t = 4 s (DSDNet's definition: the displacement at the single future step F-1, not a
  running mean over steps as ST-P3's "L2").
- minMSD with K = 12 samples over up to 5 agents (PRECOG): per scene, the minimum over
  samples k of sum_{a, t, xy} (S^k - X)^2 / (A * T), averaged over scenes.

Matching rule ("correctly detected", ``match_detections``): per sample, detections are
visited in descending score order (ties: higher detection index first); each takes the
nearest not-yet-taken valid GT agent of the same class whose centre (BEV x, y at t0) is
< ``threshold`` (1 m) away. This is the same greedy one-to-one rule as detection AP
(``inmp.metrics.detection.greedy_match``). A matched GT agent contributes at future step f
when its ``gt_future_valid[f]`` is set; unmatched GT agents and false-positive detections
contribute nothing (their effect is measured by AP).

Floors and ceilings of a predictor that picks one of K sampled candidates (each scored with
``PredictionL2`` on the same agents as the model): ``constant_velocity`` (no learning at all),
``random_candidate`` (a scorer with no skill) and ``best_candidate`` (the candidate nearest
the GT at the last step: no scorer over that candidate set can do better at t = F * dt).
"""

from __future__ import annotations

import torch
from torchmetrics import Metric

from inmp.metrics._common import MetricInputError, argsort_desc, check_shape, horizon_name
from inmp.metrics.detection import greedy_match


def match_detections(
    pred_boxes: torch.Tensor,
    pred_scores: torch.Tensor,
    pred_cls: torch.Tensor,
    pred_valid: torch.Tensor,
    gt_boxes: torch.Tensor,
    gt_cls: torch.Tensor,
    gt_valid: torch.Tensor,
    threshold: float = 1.0,
) -> torch.Tensor:
    """Detection index matched to each GT agent (module docstring), -1 if none.

    pred_boxes [B, D, 7+], pred_scores [B, D], pred_cls [B, D], pred_valid [B, D] bool,
    gt_boxes [B, N, 7+], gt_cls [B, N], gt_valid [B, N] bool -> [B, N] long.
    """
    b: dict[str, int] = {}
    check_shape("pred_boxes", pred_boxes, ("B", "D", "2+"), b)
    for name, t in (
        ("pred_scores", pred_scores),
        ("pred_cls", pred_cls),
        ("pred_valid", pred_valid),
    ):
        check_shape(name, t, ("B", "D"), b)
    check_shape("gt_boxes", gt_boxes, ("B", "N", "2+"), b)
    check_shape("gt_cls", gt_cls, ("B", "N"), b)
    check_shape("gt_valid", gt_valid, ("B", "N"), b)
    valid = pred_valid.to(torch.bool)
    det_idx = torch.arange(b["D"], device=pred_boxes.device).expand(b["B"], -1)
    # Invalid detections sort last, and greedy_match skips them.
    order = argsort_desc(valid.long(), pred_scores.double(), det_idx)
    xy = pred_boxes[..., :2].double().gather(1, order[..., None].expand(-1, -1, 2))
    m = greedy_match(
        xy,
        pred_cls.gather(1, order),
        valid.gather(1, order),
        gt_boxes[..., :2].double(),
        gt_cls,
        gt_valid.to(torch.bool),
        threshold,
    )
    out = torch.full((b["B"], b["N"]), -1, dtype=torch.long, device=pred_boxes.device)
    bi, k = (m >= 0).nonzero(as_tuple=True)
    out[bi, m[bi, k]] = order[bi, k]
    return out


def constant_velocity(boxes: torch.Tensor, num_steps: int, dt: float = 0.5) -> torch.Tensor:
    """Constant-velocity rollout, the Table 2 floor: p_f = (x, y) + (vx, vy) * (f + 1) * dt.

    boxes: [..., 7] (x, y, w, l, yaw, vx, vy) -> [..., num_steps, 2].
    """
    if boxes.shape[-1] != 7:
        raise MetricInputError(
            f"constant_velocity: boxes has shape {tuple(boxes.shape)}; expected [..., 7] "
            "(x, y, w, l, yaw, vx, vy)"
        )
    t = torch.arange(1, num_steps + 1, dtype=boxes.dtype, device=boxes.device) * dt
    return boxes[..., None, 0:2] + boxes[..., None, 5:7] * t[:, None]


def invert_index(idx: torch.Tensor, size: int) -> torch.Tensor:
    """Inverse of a one-to-one partial index map, -1 where nothing points.

    idx [B, n] long with values in [-1, size) (-1: none; the others distinct per row) ->
    [B, size] long with out[b, idx[b, i]] = i. E.g. each actor node's source agent
    (``Nodes.source``) -> each GT agent's node, or each GT agent's matched detection
    (``match_detections``) -> each detection's GT agent.
    """
    out = torch.full((idx.shape[0], size), -1, dtype=torch.long, device=idx.device)
    b, i = (idx >= 0).nonzero(as_tuple=True)
    out[b, idx[b, i]] = i
    return out


def _take_candidate(cand: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
    """cand [..., K, F, 2+], k [...] long -> the x, y of candidate k [..., F, 2]."""
    F = cand.shape[-2]
    idx = k[..., None, None, None].expand(*k.shape, 1, F, 2)
    return cand[..., :2].gather(-3, idx).squeeze(-3)


def best_candidate(cand: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """The candidate nearest ``target`` at the last step (the sampler's ceiling at t = F * dt).

    cand [..., K, F, 2+], target [..., F, 2+] -> [..., F, 2] (x, y); ties: the lower index.
    Only the last step is minimised, so earlier steps of the result are no ceiling.
    """
    if cand.dim() < 3 or cand.shape[:-3] != target.shape[:-2] or cand.shape[-2] != target.shape[-2]:
        raise MetricInputError(
            f"best_candidate: cand {tuple(cand.shape)} must be [..., K, F, 2+] and target "
            f"{tuple(target.shape)} [..., F, 2+] with the same leading dims and F"
        )
    err = (cand[..., -1, :2].double() - target[..., None, -1, :2].double()).norm(dim=-1)  # [..., K]
    return _take_candidate(cand, err.argmin(-1))


def random_candidate(cand: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
    """One candidate drawn uniformly per leading index (a scorer with no skill).

    cand [..., K, F, 2+] -> [..., F, 2] (x, y). One draw per leading index whether or not that
    row is used later, so the stream (and the result) depends on shapes and seed only; drawn on
    the generator's device, so a seed gives the same choice on CPU and GPU.
    """
    if cand.dim() < 3:
        raise MetricInputError(
            f"random_candidate: cand {tuple(cand.shape)} must be [..., K, F, 2+]"
        )
    k = torch.randint(cand.shape[-3], cand.shape[:-3], generator=generator, device=generator.device)
    return _take_candidate(cand, k.to(cand.device))


class PredictionL2(Metric):
    """Mean L2 displacement of matched agents' predicted futures at each future step.

    Args:
        num_steps: F, future steps (8 at 0.5 s = 4 s).
        dt: step length in seconds (names the keys).
        threshold: matching centre distance in metres.

    update(pred_traj [B, D, F, 2], gt_future [B, N, F, 2+], gt_future_valid [B, N, F], then
    either ``match`` [B, N] (from ``match_detections``) or all of the detection fields
    pred_boxes, pred_scores, pred_cls, pred_valid, gt_boxes, gt_cls, gt_valid).

    compute() -> {"L2": at the last step (DSDNet's L2 at t = F * dt), "L2@0.5s" ... "L2@4.0s"
    per step, "L2_agents": matched agents counted at the last step}. A step without any
    matched valid agent gives NaN.
    """

    full_state_update = False
    is_differentiable = False
    higher_is_better = False

    def __init__(
        self, num_steps: int = 8, dt: float = 0.5, threshold: float = 1.0, **kwargs
    ) -> None:
        super().__init__(**kwargs)
        self.num_steps, self.dt, self.threshold = num_steps, dt, threshold
        self.add_state(
            "err_sum", default=torch.zeros(num_steps, dtype=torch.float64), dist_reduce_fx="sum"
        )
        self.add_state(
            "count", default=torch.zeros(num_steps, dtype=torch.float64), dist_reduce_fx="sum"
        )

    def update(
        self,
        pred_traj: torch.Tensor,
        gt_future: torch.Tensor,
        gt_future_valid: torch.Tensor,
        match: torch.Tensor | None = None,
        **detections: torch.Tensor,
    ) -> None:
        b: dict[str, int] = {"F": self.num_steps}
        check_shape("pred_traj", pred_traj, ("B", "D", "F", 2), b)
        check_shape("gt_future", gt_future, ("B", "N", "F", "2+"), b)
        check_shape("gt_future_valid", gt_future_valid, ("B", "N", "F"), b)
        if match is None:
            needed = (
                "pred_boxes",
                "pred_scores",
                "pred_cls",
                "pred_valid",
                "gt_boxes",
                "gt_cls",
                "gt_valid",
            )
            missing = [k for k in needed if k not in detections]
            if missing:
                raise MetricInputError(
                    f"PredictionL2.update: pass match=match_detections(...) or all detection "
                    f"fields; missing {missing}"
                )
            match = match_detections(**{k: detections[k] for k in needed}, threshold=self.threshold)
        check_shape("match", match, ("B", "N"), b)
        if b["D"] == 0:
            return  # nothing detected: no matched agent to measure
        matched = match >= 0
        traj = pred_traj.gather(1, match.clamp(min=0)[..., None, None].expand(-1, -1, b["F"], 2))
        err = (traj.double() - gt_future[..., :2].double()).norm(dim=-1)  # [B, N, F]
        use = matched[..., None] & gt_future_valid.to(torch.bool)
        self.err_sum += (err * use).sum(dim=(0, 1))
        self.count += use.sum(dim=(0, 1))

    def compute(self) -> dict[str, torch.Tensor]:
        per_step = self.err_sum / self.count  # 0 / 0 -> NaN for steps without agents
        out = {"L2": per_step[-1], "L2_agents": self.count[-1]}
        out.update({f"L2@{horizon_name(f, self.dt)}": per_step[f] for f in range(self.num_steps)})
        return out


class MinMSD(Metric):
    """PRECOG's minMSD over K samples of up to ``max_agents`` agents per scene.

    update(samples [B, K, A, F, 2], gt [B, A, F, 2+], valid [B, A] or [B, A, F] bool):
    per scene, min over k of the squared error summed over valid (agent, step, xy) divided by
    the number of valid (agent, step) pairs (A * F when all are valid); scenes without any
    valid pair are skipped. compute() -> {"minMSD": mean over scenes, "minMSD_scenes": count}.
    Choosing which (<= 5, correctly detected) agents enter is the caller's job.
    """

    full_state_update = False
    is_differentiable = False
    higher_is_better = False

    def __init__(self, num_samples: int = 12, max_agents: int = 5, **kwargs) -> None:
        super().__init__(**kwargs)
        self.num_samples, self.max_agents = num_samples, max_agents
        self.add_state(
            "msd_sum", default=torch.zeros((), dtype=torch.float64), dist_reduce_fx="sum"
        )
        self.add_state("scenes", default=torch.zeros((), dtype=torch.float64), dist_reduce_fx="sum")

    def update(self, samples: torch.Tensor, gt: torch.Tensor, valid: torch.Tensor) -> None:
        b: dict[str, int] = {"K": self.num_samples}
        check_shape("samples", samples, ("B", "K", "A", "F", 2), b)
        check_shape("gt", gt, ("B", "A", "F", "2+"), b)
        if b["A"] > self.max_agents:
            raise MetricInputError(
                f"MinMSD: {b['A']} agents per scene, at most max_agents={self.max_agents}; "
                "select the agents before update"
            )
        if valid.dim() == 2:
            check_shape("valid", valid, ("B", "A"), b)
            valid = valid[..., None].expand(-1, -1, b["F"])
        check_shape("valid", valid, ("B", "A", "F"), b)
        v = valid.to(torch.bool)
        sq = ((samples.double() - gt[:, None, ..., :2].double()) ** 2).sum(-1)  # [B, K, A, F]
        pairs = v.sum(dim=(1, 2)).double()  # [B]
        msd = (sq * v[:, None]).sum(dim=(2, 3)) / pairs.clamp(min=1)[:, None]  # [B, K]
        keep = pairs > 0
        self.msd_sum += msd.min(dim=1).values[keep].sum()
        self.scenes += keep.sum()

    def compute(self) -> dict[str, torch.Tensor]:
        return {"minMSD": self.msd_sum / self.scenes, "minMSD_scenes": self.scenes}


class VelocityError(Metric):
    """Mean |v_det - v_gt| (m/s, BEV) of the detections matched to GT agents (``match``), and
    the same for the floor that gives every agent the SDV's own velocity (``ego_vel_err``):
    a detector that cannot see motion scores near the floor, since traffic moves with the SDV.

    update(det_boxes [B, D, 7], gt_boxes [B, M, 7], match [B, M] (detection index or -1),
    ego_speed [B]); boxes carry (vx, vy) at 5:7 in the t0 ego frame (the SDV moves along +x).
    compute() -> {"vel_err", "ego_vel_err", "vel_err_agents"}.
    """

    full_state_update = False

    def __init__(self) -> None:
        super().__init__()
        for name in ("err", "floor", "n"):
            self.add_state(
                name, default=torch.tensor(0.0, dtype=torch.float64), dist_reduce_fx="sum"
            )

    def update(
        self,
        det_boxes: torch.Tensor,
        gt_boxes: torch.Tensor,
        match: torch.Tensor,
        ego_speed: torch.Tensor,
    ) -> None:
        b: dict[str, int] = {}
        check_shape("det_boxes", det_boxes, ("B", "D", "7+"), b)
        check_shape("gt_boxes", gt_boxes, ("B", "M", "7+"), b)
        check_shape("match", match, ("B", "M"), b)
        check_shape("ego_speed", ego_speed, ("B",), b)
        ok = match >= 0
        det_v = torch.gather(
            det_boxes[..., 5:7].double(), 1, match.clamp_min(0)[..., None].expand(-1, -1, 2)
        )
        gt_v = gt_boxes[..., 5:7].double()
        ego_v = torch.stack([ego_speed.double(), torch.zeros_like(ego_speed.double())], -1)
        self.err += torch.linalg.vector_norm(det_v - gt_v, dim=-1)[ok].sum()
        self.floor += torch.linalg.vector_norm(ego_v[:, None] - gt_v, dim=-1)[ok].sum()
        self.n += ok.sum()

    def compute(self) -> dict[str, torch.Tensor]:
        if self.n == 0:
            nan = torch.tensor(float("nan"), dtype=torch.float64)
            return {"vel_err": nan, "ego_vel_err": nan, "vel_err_agents": self.n}
        return {
            "vel_err": self.err / self.n,
            "ego_vel_err": self.floor / self.n,
            "vel_err_agents": self.n,
        }
