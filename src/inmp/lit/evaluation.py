"""Open-loop metrics of one network output against its batch (Tables 1-2, planning L2).

Joins ``InmpOutput`` to the plain metrics of ``inmp.metrics``. Prediction metrics use the
actors the network planned against (its N nearest detections): a GT agent counts when one of
those detections matches it (``inmp.metrics.match_detections``, 1 m). The constant-velocity
floor (Table 2) is measured on exactly the same matched agents.
"""

from __future__ import annotations

import torch
from torch import nn

from inmp.data.sample import Batch
from inmp.metrics import (
    DetectionAP,
    MinMSD,
    PlanCollisionRate,
    PlanningL2,
    PredictionL2,
    constant_velocity,
    match_detections,
)
from inmp.model.inmp import InmpOutput, gather_rows

MINMSD_SAMPLES, MINMSD_AGENTS = 12, 5


class OpenLoopMetrics(nn.Module):
    """update(out, batch) after an inference forward; compute() -> flat dict of floats."""

    def __init__(self, future: int = 8, dt: float = 0.5, thresholds=(0.5, 1.0, 2.0, 4.0)) -> None:
        super().__init__()
        self.future, self.dt = future, dt
        self.ap = DetectionAP(thresholds=thresholds)
        self.l2 = PredictionL2(num_steps=future, dt=dt)
        self.l2_cv = PredictionL2(num_steps=future, dt=dt)
        self.minmsd = MinMSD(num_samples=MINMSD_SAMPLES, max_agents=MINMSD_AGENTS)
        self.plan_l2 = PlanningL2(num_steps=future, dt=dt)
        self.plan_col = PlanCollisionRate(num_steps=future, dt=dt)
        self._gen = torch.Generator().manual_seed(0)

    @torch.no_grad()
    def update(self, out: InmpOutput, batch: Batch, out_gt: InmpOutput | None = None) -> None:
        d = out.detections
        self.ap.update(d.boxes, d.scores, d.cls, d.valid, batch.agent_boxes, batch.agent_cls,
                       batch.agent_valid)
        # the detections that became actors, in node order
        src = out.nodes.source
        nb = {k: gather_rows(getattr(d, k), src.clamp_min(0)) for k in ("boxes", "scores", "cls")}
        nvalid = src >= 0
        match = match_detections(nb["boxes"], nb["scores"], nb["cls"], nvalid, batch.agent_boxes,
                                 batch.agent_cls, batch.agent_valid)
        gt_fut, gt_ok = batch.agent_future[..., :2], batch.agent_future_valid
        self.l2.update(out.actor_predictions[..., :2], gt_fut, gt_ok, match=match)
        cv = constant_velocity(nb["boxes"], self.future, self.dt)
        self.l2_cv.update(cv, gt_fut, gt_ok, match=match)
        self._update_minmsd(out, match, gt_fut, gt_ok)
        self.plan_l2.update(out.ego_plan, batch.ego_future)
        self.plan_col.update(out.ego_plan, batch.ego_size, batch.agent_future,
                             batch.agent_future_valid, batch.agent_boxes[..., 2:4])

    def _update_minmsd(self, out: InmpOutput, match: torch.Tensor, gt_fut: torch.Tensor,
                       gt_ok: torch.Tensor) -> None:
        """12 joint samples from the actors' predicted distributions, first 5 matched agents."""
        B, N = match.shape
        probs = out.plan.prediction_probs  # [B, Na, K]
        Na, K = probs.shape[1:]
        draws = torch.multinomial(probs.reshape(-1, K).float().clamp_min(1e-12).cpu(),
                                  MINMSD_SAMPLES, replacement=True, generator=self._gen)
        draws = draws.view(B, Na, MINMSD_SAMPLES).to(probs.device)
        cand = out.cand[:, 1:]  # [B, Na, K, F, 3]
        A = MINMSD_AGENTS
        gt_sel = gt_fut.new_zeros(B, A, self.future, 2)
        samples = gt_fut.new_zeros(B, MINMSD_SAMPLES, A, self.future, 2)
        valid = torch.zeros(B, A, self.future, dtype=torch.bool, device=gt_fut.device)
        for b in range(B):
            gts = torch.nonzero(match[b] >= 0).flatten()[:A]
            for a, g in enumerate(gts.tolist()):
                node = int(match[b, g])
                gt_sel[b, a] = gt_fut[b, g]
                valid[b, a] = gt_ok[b, g]
                samples[b, :, a] = cand[b, node, draws[b, node], :, :2]
        self.minmsd.update(samples, gt_sel, valid)

    def compute(self) -> dict[str, float]:
        res: dict[str, float] = {}
        res.update(_floats(self.ap.compute()))
        res.update(_floats(self.l2.compute()))
        res.update({f"cv_{k}": v for k, v in _floats(self.l2_cv.compute()).items()})
        res.update(_floats(self.minmsd.compute()))
        res.update(_floats(self.plan_l2.compute()))
        res.update(_floats(self.plan_col.compute()))
        return res

    def reset(self) -> None:
        for m in (self.ap, self.l2, self.l2_cv, self.minmsd, self.plan_l2, self.plan_col):
            m.reset()


def _floats(d: dict) -> dict[str, float]:
    return {k: float(v) for k, v in d.items()}
