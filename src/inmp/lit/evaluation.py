"""Open-loop metrics of one network output against its batch (Tables 1-2, planning L2), with floors.

Joins ``InmpOutput`` to the plain metrics of ``inmp.metrics``. ``update(out, batch, out_gt)``
takes the inference forward ``out`` (actors = its N nearest detections) and, optionally,
``out_gt``: the same network on the same F_b with privileged perception (actors = the N nearest
GT agents' exact present state, ``InmpNet.gt_actor_nodes``; no GT candidate inserted).

Keys of ``compute()``; ``{T}`` is the last future step, F * dt = ``4.0s`` in every preset, and
every ``...@{T}`` floor is the displacement at that single step (DSDNet's L2, as ``L2``):

Prediction on matched detections: the actors of ``out`` whose detection matches a GT agent
(``inmp.metrics.match_detections``, 1 m); a matched agent counts at a step where its future
is valid. Every key of this group is on exactly these agents.
- ``L2``, ``L2@0.5s`` .. ``L2@{T}``, ``L2_agents``: the actor's chosen candidate (argmax of the
  distribution the plan used); ``minMSD``: 12 samples of it, first 5 matched agents.
- ``mean_L2@{T}``: the mean of the actor's candidates under its marginal (``actor_mean_xy``,
  the point prediction of least expected L2; ``L2`` scores the mode).
- ``cv_L2``, ``cv_L2@...``, ``cv_L2_agents``: constant velocity from the same detections' boxes.
- ``cv_gt_L2@{T}``: constant velocity from the matched GT agents' own t0 state (x, y, vx, vy),
  so the detector's share of ``cv_L2`` shows beside it.
- ``best_cand_L2@{T}``: the actor's candidate nearest the GT at T (the sampler's ceiling).
- ``random_cand_L2@{T}``: one of the actor's K candidates drawn uniformly (no-skill scorer).
- ``vel_err``, ``vel_err_agents``: the matched detections' velocity error |v_det - v_gt| (m/s);
  ``ego_vel_err`` its floor, every agent given the SDV's own velocity.

Prediction with GT actors (``out_gt``; no matching: every actor node, i.e. one of the N nearest
GT agents, whose whole future is valid):
- ``gt_actor_L2@{T}``, ``gt_actor_L2_agents``: the chosen candidate, and how many agents.
- ``gt_actor_mean_L2@{T}``: the marginal mean, as ``mean_L2`` above.
- ``gt_actor_cv_gt_L2@{T}``: constant velocity from those agents' GT state.
- ``gt_actor_best_cand_L2@{T}``, ``gt_actor_random_cand_L2@{T}``: as above, on ``out_gt.cand``.

Planning (the ego against the expert's future ``batch.ego_future``):
- ``plan_L2@...``, ``plan_L2_avg@...``, ``plan_collision_rate...``: the plan tau_0* of ``out``.
- ``gt_actor_plan_L2@{T}``: the plan of ``out_gt`` (the same planner with privileged perception).
- ``ego_cv_L2@{T}``: straight along x at the ego's current speed.
- ``ego_best_cand_L2@{T}``: the ego's candidate (of ``out``) nearest the expert at T.
- ``ego_random_cand_L2@{T}``: one of the ego's K candidates drawn uniformly.

Without ``out_gt`` the ``gt_actor_*`` keys are NaN. Random candidates come from their own
generator (seed ``RANDOM_CAND_SEED``, re-seeded by ``reset``), so they leave minMSD's draws
alone and every validation epoch draws the same on the same data.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from inmp.core.sample import Batch
from inmp.metrics import (
    DetectionAP,
    MinMSD,
    PlanCollisionRate,
    PlanningL2,
    PredictionL2,
    VelocityError,
    best_candidate,
    constant_velocity,
    ego_constant_velocity,
    invert_index,
    match_detections,
    random_candidate,
)
from inmp.metrics._common import horizon_name
from inmp.model.detection import Detections
from inmp.model.inmp import InmpOutput, gather_rows

# AP ranks every detection down to this score (up to AP_MAX_DET per frame), whatever the
# planner's score_thresh: focal-loss scores sit lower than mined ones, and a 0.2 cut ended the
# precision-recall curve early
AP_SCORE_THRESH, AP_MAX_DET = 0.05, 100

MINMSD_SAMPLES, MINMSD_AGENTS = 12, 5
RANDOM_CAND_SEED = 1
# Floors scored at the last step only (key "{name}_L2@{T}"); the gt_actor_ ones need out_gt.
PREDICTION_FLOORS = (
    "mean",
    "gt_actor_mean",
    "cv_gt",
    "best_cand",
    "random_cand",
    "gt_actor",
    "gt_actor_cv_gt",
    "gt_actor_best_cand",
    "gt_actor_random_cand",
)
PLANNING_FLOORS = ("gt_actor_plan", "ego_cv", "ego_best_cand", "ego_random_cand")


class OpenLoopMetrics(nn.Module):
    """update(out, batch, out_gt=None) after an inference forward; compute() -> flat dict of
    floats (keys in the module docstring)."""

    def __init__(self, future: int = 8, dt: float = 0.5, thresholds=(0.5, 1.0, 2.0, 4.0)) -> None:
        super().__init__()
        self.future, self.dt = future, dt
        self.horizon = horizon_name(future - 1, dt)
        self.ap = DetectionAP(thresholds=thresholds)
        self.l2 = PredictionL2(num_steps=future, dt=dt)
        self.l2_cv = PredictionL2(num_steps=future, dt=dt)
        self.minmsd = MinMSD(num_samples=MINMSD_SAMPLES, max_agents=MINMSD_AGENTS)
        self.vel = VelocityError()
        self.plan_l2 = PlanningL2(num_steps=future, dt=dt)
        self.plan_col = PlanCollisionRate(num_steps=future, dt=dt)
        self.pred_floors = nn.ModuleDict(
            {k: PredictionL2(num_steps=future, dt=dt) for k in PREDICTION_FLOORS}
        )
        self.plan_floors = nn.ModuleDict(
            {k: PlanningL2(num_steps=future, dt=dt) for k in PLANNING_FLOORS}
        )
        self._gen = torch.Generator().manual_seed(0)
        self._cand_gen = torch.Generator().manual_seed(RANDOM_CAND_SEED)

    @torch.no_grad()
    def update(
        self,
        out: InmpOutput,
        batch: Batch,
        out_gt: InmpOutput | None = None,
        ap_detections: Detections | None = None,
    ) -> None:
        """``ap_detections``: the detections AP ranks (default ``out.detections``, the planner's);
        ``InmpModule`` passes them at AP_SCORE_THRESH, so that the planner's operating point
        does not cut the precision-recall curve."""
        d = out.detections
        a = ap_detections if ap_detections is not None else d
        self.ap.update(
            a.boxes, a.scores, a.cls, a.valid, batch.agent_boxes, batch.agent_cls, batch.agent_valid
        )
        # the detections that became actors, in node order
        src = out.nodes.source
        nb = {k: gather_rows(getattr(d, k), src.clamp_min(0)) for k in ("boxes", "scores", "cls")}
        nvalid = src >= 0
        match = match_detections(
            nb["boxes"],
            nb["scores"],
            nb["cls"],
            nvalid,
            batch.agent_boxes,
            batch.agent_cls,
            batch.agent_valid,
        )
        gt_fut, gt_ok = batch.agent_future[..., :2], batch.agent_future_valid
        self.l2.update(out.actor_predictions[..., :2], gt_fut, gt_ok, match=match)
        cv = constant_velocity(nb["boxes"], self.future, self.dt)
        self.l2_cv.update(cv, gt_fut, gt_ok, match=match)
        self._update_minmsd(out, match, gt_fut, gt_ok)
        self.vel.update(nb["boxes"], batch.agent_boxes, match, batch.ego_speed)
        self.plan_l2.update(out.ego_plan, batch.ego_future)
        self.plan_col.update(
            out.ego_plan,
            batch.ego_size,
            batch.agent_future,
            batch.agent_future_valid,
            batch.agent_boxes[..., 2:4],
        )
        self._update_prediction_floors(
            "", out, batch, invert_index(match, src.shape[1]), gt_ok, {"mean": out.actor_mean_xy}
        )
        if out_gt is not None:
            # no matching: the actors are GT agents; only those with a whole known future count
            full = gt_ok & gt_ok.all(-1, keepdim=True)
            self._update_prediction_floors(
                "gt_actor_",
                out_gt,
                batch,
                out_gt.nodes.source,
                full,
                {
                    "gt_actor": out_gt.actor_predictions[..., :2],
                    "gt_actor_mean": out_gt.actor_mean_xy,
                },
            )
        self._update_planning_floors(out, batch, out_gt)

    def _update_prediction_floors(
        self,
        prefix: str,
        out: InmpOutput,
        batch: Batch,
        node_agent: torch.Tensor,
        gt_ok: torch.Tensor,
        named: dict[str, torch.Tensor] | None = None,
    ) -> None:
        """CV from GT state, best and random candidate (keys ``prefix`` + name) of the actor
        nodes of ``out`` that have a GT agent: node_agent [B, N] (its index in batch.agent_*,
        -1 none), gt_ok [B, M, F] (the agent steps that count); ``named``: more node-order
        trajectories [B, N, F, 2] under their own keys. All scored by the same PredictionL2."""
        take = node_agent.clamp_min(0)
        match = invert_index(node_agent, gt_ok.shape[1])  # [B, M] each GT agent's node
        gt_fut = batch.agent_future[..., :2]
        cand = out.cand[:, 1:]  # [B, N, K, F, 3]
        trajs = {  # each [B, N, F, 2], node order
            "cv_gt": constant_velocity(gather_rows(batch.agent_boxes, take), self.future, self.dt),
            "best_cand": best_candidate(cand, gather_rows(gt_fut, take)),
            "random_cand": random_candidate(cand, self._cand_gen),
        }
        trajs = {prefix + k: v for k, v in trajs.items()} | (named or {})
        for name, traj in trajs.items():
            self.pred_floors[name].update(traj, gt_fut, gt_ok, match=match)

    def _update_planning_floors(
        self, out: InmpOutput, batch: Batch, out_gt: InmpOutput | None
    ) -> None:
        """The ego's CV, best and random candidate of ``out``, and the plan of ``out_gt``."""
        ego_cand, expert = out.cand[:, 0], batch.ego_future  # [B, K, F, 3], [B, F, 3]
        plans = {
            "ego_cv": ego_constant_velocity(batch.ego_speed, self.future, self.dt),
            "ego_best_cand": best_candidate(ego_cand, expert),
            "ego_random_cand": random_candidate(ego_cand, self._cand_gen),
        }
        if out_gt is not None:
            plans["gt_actor_plan"] = out_gt.ego_plan
        for name, plan in plans.items():
            self.plan_floors[name].update(plan, expert)

    def _update_minmsd(
        self, out: InmpOutput, match: torch.Tensor, gt_fut: torch.Tensor, gt_ok: torch.Tensor
    ) -> None:
        """12 joint samples from the actors' predicted distributions, first 5 matched agents."""
        B, N = match.shape
        probs = out.plan.prediction_probs  # [B, Na, K]
        Na, K = probs.shape[1:]
        draws = torch.multinomial(
            probs.reshape(-1, K).float().clamp_min(1e-12).cpu(),
            MINMSD_SAMPLES,
            replacement=True,
            generator=self._gen,
        )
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
        res.update(_floats(self.vel.compute()))
        res.update(_floats(self.plan_l2.compute()))
        res.update(_floats(self.plan_col.compute()))
        t = self.horizon
        for name, m in self.pred_floors.items():
            r = _floats(m.compute()) if m.update_called else {}  # gt_actor_*: NaN without out_gt
            res[f"{name}_L2@{t}"] = r.get(f"L2@{t}", math.nan)
            if name == "gt_actor":
                res["gt_actor_L2_agents"] = r.get("L2_agents", 0.0)
        for name, m in self.plan_floors.items():
            r = _floats(m.compute()) if m.update_called else {}
            res[f"{name}_L2@{t}"] = r.get(f"plan_L2@{t}", math.nan)
        return res

    def reset(self) -> None:
        for m in (
            self.ap,
            self.l2,
            self.l2_cv,
            self.minmsd,
            self.vel,
            self.plan_l2,
            self.plan_col,
            *self.pred_floors.values(),
            *self.plan_floors.values(),
        ):
            m.reset()
        self._cand_gen.manual_seed(RANDOM_CAND_SEED)


def _floats(d: dict) -> dict[str, float]:
    return {k: float(v) for k, v in d.items()}
