"""InmpNet: the whole network of paper §3 — F_b (3.1), detection (3.2), prediction + planning (3.3).

``use_flow`` on is the teacher INMP-T (flow features concatenated before the lift), off the
student INMP-S. The graph has V = N + 1 nodes: node 0 is the SDV (tau_0), nodes 1..N the
actors. In training the actors are the N nearest ground-truth agents (teacher forcing, so L_P
has targets); at inference they are the N nearest detections. Teacher and student score the
same candidates when ``cand`` is passed in (L_DP compares their distributions per candidate).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import nn

from inmp import VEHICLE
from inmp.core.sample import Batch
from inmp.model.bev import BevConfig, BevEncoder
from inmp.model.detection import (
    AnchorConfig,
    DetectionHead,
    Detections,
    detect,
    make_anchors,
    shift_velocity,
)
from inmp.model.drivable import DrivableEnergy
from inmp.model.ego_history import EgoHistoryEnergy
from inmp.model.energy import SafetyEnergy, UnaryEnergy
from inmp.model.goal import GoalEnergy
from inmp.model.interaction import InteractionEnergy
from inmp.model.occupancy import OccupancyHead
from inmp.model.planner import PlanOutput, plan
from inmp.model.route_ahead import RouteAheadEnergy
from inmp.model.sampler import TrajectorySampler, insert_ground_truth


@dataclass
class Nodes:
    """The graph's nodes. state [B, V, 4] (x, y, yaw, speed) at t0; size [B, V, 2] (w, l);
    cls [B, V]; valid [B, V] bool (node 0 always); gt [B, V, F, 3] future and gt_valid [B, V]
    (whole future known) — zeros / False at inference; source [B, N] index of each actor in
    the batch's agents (GT) or detections, -1 for empty slots."""

    state: torch.Tensor
    size: torch.Tensor
    cls: torch.Tensor
    valid: torch.Tensor
    gt: torch.Tensor
    gt_valid: torch.Tensor
    source: torch.Tensor


@dataclass
class InmpOutput:
    """F_b [B, C, X, Y]; cls_logits [B, X, Y, A, 3]; reg [B, X, Y, A, 8]; nodes; cand
    [B, V, K, F, 3]; U_mask [B, V, K] (None at inference); E_a [B, V, K]; E_s [B, V, V, K, K]
    (with E_x added where the net has one); E_g [B, K]; plan (PlanOutput: marginals,
    conditionals, tau_0*, predictions); detections (inference only); depth_logits
    [B, C, D, h, w] of the t0 frame (when the encoder ran in this forward, for
    ``inmp.losses.depth``); occupancy: the occupancy head's (logits [B, 2, X, Y], velocity
    [B, 2, X, Y]) when the net has one."""

    F_b: torch.Tensor
    cls_logits: torch.Tensor
    reg: torch.Tensor
    nodes: Nodes
    cand: torch.Tensor
    U_mask: torch.Tensor | None
    E_a: torch.Tensor
    E_s: torch.Tensor
    E_g: torch.Tensor
    plan: PlanOutput
    detections: Detections | None
    depth_logits: torch.Tensor | None = None
    occupancy: tuple[torch.Tensor, torch.Tensor] | None = None

    @property
    def ego_plan(self) -> torch.Tensor:
        """tau_0* [B, F, 3]."""
        b = torch.arange(self.cand.shape[0], device=self.cand.device)
        return self.cand[b, 0, self.plan.ego_index]

    @property
    def actor_predictions(self) -> torch.Tensor:
        """The most likely candidate of each actor [B, N, F, 3] (zeros for empty slots)."""
        B, V, K, F, _ = self.cand.shape
        idx = self.plan.predictions.clamp_min(0)[..., None, None, None].expand(B, V - 1, 1, F, 3)
        traj = self.cand[:, 1:].gather(2, idx).squeeze(2)
        return traj * (self.plan.predictions >= 0)[..., None, None]

    @property
    def actor_mean_xy(self) -> torch.Tensor:
        """The mean (x, y) of each actor's candidates under its marginal p(tau_i) [B, N, F, 2]
        (zeros for empty slots): the point prediction of least expected L2 under the model,
        beside ``actor_predictions``, its mode."""
        p = self.plan.marginals[:, 1:]  # [B, N, K]
        xy = (p[..., None, None] * self.cand[:, 1:, ..., :2]).sum(2)
        return xy * (self.plan.predictions >= 0)[..., None, None]


# the paper's decoding: tau_0* = argmin, predictions = argmax (inmp.model.planner)
ARGMIN_DECODING = {"plan_mbr": 0.0, "prediction_mbr": 0.0}


class InmpNet(nn.Module):
    """Paper §3 end to end. Every argument is a key of ``conf/model/*.yaml`` (built there by
    ``inmp.jobs.schema.build_net``), except ``planner``, the planner group.

    bev: F_b's encoder (§3.1); anchors: the detection head's anchors (§3.2); sampler: the K
    candidates of every node (§3.3); unary / safety: keyword arguments of E_a (``UnaryEnergy``)
    and E_s (``SafetyEnergy``); detection: of ``detect`` at inference (score threshold, NMS);
    planner: of ``inmp.model.planner.plan`` (mode, LBP iterations, yield_prob, ...);
    head_hidden: width of the detection branches; max_actors: N; gt_threshold: radius of
    U(tau_hat); goal_weight: init of E_g's learned w_g; eval_goal_weight: the fixed w_g in eval
    mode (None: the learned one); goal: E_g's other keyword arguments (``GoalEnergy``: the
    dead-end cost of a route of lanes); drivable_weight: w_r of E_r, the SDV's off-road energy in
    eval mode (``inmp.model.drivable``; 0: off, the paper's cost); drivable_margin: E_r's h, how
    far to either side of a waypoint the road must go on (m; 0: the waypoint only);
    drivable_lane_width: E_r's W, the route's lanes stand in for the raster beyond it (m; 0:
    nothing judged there); occupancy_hidden: width of
    the dense BEV occupancy + velocity head (``inmp.model.occupancy``, beyond the paper; 0:
    none, the paper's network); interaction: keyword arguments of E_x, the learned SDV-actor
    interaction energy added to E_s (``inmp.model.interaction``, beyond the paper; hidden 0:
    none, the paper's joint); ego_history: keyword arguments of E_h, the learned energy of the
    SDV's candidates given its past poses, added to its E_a (``inmp.model.ego_history``, beyond
    the paper; hidden 0: none); route_ahead: keyword arguments of E_m, the learned energy of the
    SDV's candidates given the route ahead, added to its E_a (``inmp.model.route_ahead``, beyond
    the paper; hidden 0: none); eval_plan_mbr / eval_prediction_mbr: T of the minimum-Bayes-risk
    decoding of tau_0* / the actors' predictions in eval mode (``inmp.model.planner``, beyond the
    paper; 0: argmin / argmax, the paper's; training always takes those).
    """

    def __init__(
        self,
        bev: BevConfig,
        anchors: AnchorConfig,
        sampler: TrajectorySampler,
        unary: dict,
        safety: dict,
        detection: dict,
        planner: dict,
        head_hidden: int,
        max_actors: int,
        gt_threshold: float,
        goal_weight: float,
        eval_goal_weight: float | None,
        goal: dict,
        drivable_weight: float,
        drivable_margin: float,
        drivable_lane_width: float,
        occupancy_hidden: int,
        interaction: dict,
        ego_history: dict,
        route_ahead: dict,
        eval_plan_mbr: float,
        eval_prediction_mbr: float,
    ) -> None:
        super().__init__()
        self.bev_cfg, self.anchor_cfg, self.sampler = bev, anchors, sampler
        self.encoder = BevEncoder(bev)
        # relative velocities need the SDV's speed, which F_b does not carry: one more channel
        head_in = bev.bev_channels + int(anchors.vel_relative)
        self.head = DetectionHead(head_in, anchors.num_anchors, hidden=head_hidden)
        self.occupancy = (
            OccupancyHead(bev.bev_channels, occupancy_hidden) if occupancy_hidden else None
        )
        self.E_a = UnaryEnergy(bev.bev_channels, bev.grid, sampler.F, dt=sampler.dt, **unary)
        self.E_s = SafetyEnergy(dt=sampler.dt, **safety)
        self.E_x = (
            InteractionEnergy(sampler.F, **interaction) if interaction.get("hidden", 0) else None
        )
        self.E_h = (
            EgoHistoryEnergy(sampler.F, bev.num_past, sampler.dt, **ego_history)
            if ego_history.get("hidden", 0)
            else None
        )
        self.E_m = (
            RouteAheadEnergy(sampler.F, sampler.dt, **route_ahead)
            if route_ahead.get("hidden", 0)
            else None
        )
        self.E_g = GoalEnergy(goal_weight, eval_goal_weight, **goal)
        self.E_r = DrivableEnergy(bev.grid, drivable_weight, drivable_margin, drivable_lane_width)
        self.max_actors, self.gt_threshold = max_actors, gt_threshold
        self.planner_cfg = dict(planner)
        self.mbr = dict(ARGMIN_DECODING)  # eval mode's decoding
        self.set_mbr("model.eval_", eval_plan_mbr, eval_prediction_mbr)
        self.detection_cfg = dict(detection)
        self.register_buffer("anchors", make_anchors(bev.grid, anchors), persistent=False)

    @property
    def use_flow(self) -> bool:
        return self.bev_cfg.use_flow

    def encode(self, batch: Batch, return_depth: bool = False):
        """F_b [B, C, X, Y] from the batch's cameras (+ flow for the teacher) and HD map; with
        ``return_depth`` also the t0 frame's depth logits [B, C, D, h, w]."""
        return self.encoder(
            batch.images,
            batch.intrinsics,
            batch.cam_to_ego,
            batch.ego_past_poses,
            batch.hd_map,
            batch.flow if self.use_flow else None,
            return_depth=return_depth,
        )

    def gt_nodes(self, batch: Batch) -> Nodes:
        """Ego + the ``max_actors`` nearest valid GT agents, with their futures (teacher
        forcing); the SDV's future only where ``batch.ego_future_valid`` (None: everywhere)."""
        order = _nearest(batch.agent_boxes[..., :2], batch.agent_valid, self.max_actors)
        take = order.clamp_min(0)
        valid = (order >= 0) & gather_rows(batch.agent_valid, take)
        fut_ok = gather_rows(batch.agent_future_valid, take).all(-1) & valid
        return _nodes(
            batch,
            gather_rows(batch.agent_boxes, take),
            gather_rows(batch.agent_cls, take),
            valid,
            torch.where(valid, order, torch.full_like(order, -1)),
            gather_rows(batch.agent_future, take),
            fut_ok,
            ego_gt=True if batch.ego_future_valid is None else batch.ego_future_valid,
        )

    def gt_actor_nodes(self, batch: Batch) -> Nodes:
        """Privileged perception: the GT agents' exact present state as the actors, but no
        future for anyone (no GT candidate is inserted), as the planner would see them at
        inference with a perfect detector."""
        n = self.gt_nodes(batch)
        return Nodes(
            n.state,
            n.size,
            n.cls,
            n.valid,
            torch.zeros_like(n.gt),
            torch.zeros_like(n.gt_valid),
            n.source,
        )

    def set_planner_mode(self, mode: str) -> None:
        """interactive (f_I, eq. 13) | non_interactive (f_NI): the cost at inference only, so
        one checkpoint can be evaluated both ways."""
        if mode not in ("interactive", "non_interactive"):
            raise ValueError(f"planner.mode={mode!r} must be interactive or non_interactive")
        self.planner_cfg["mode"] = mode

    def set_inference(
        self,
        yield_prob: float | None = None,
        score_thresh: float | None = None,
        goal_weight: float | None = None,
        safety_weight: float | None = None,
        drivable_weight: float | None = None,
        drivable_margin: float | None = None,
        drivable_lane_width: float | None = None,
        d_safe: float | None = None,
        d_lon: float | None = None,
        d_actors: float | None = None,
        dead_end_length: float | None = None,
        dead_end_cost: float | None = None,
        progress_weight: float | None = None,
        plan_mbr: float | None = None,
        prediction_mbr: float | None = None,
        keep_speed_prob: float | None = None,
    ) -> None:
        """Inference knobs that change no weight (None leaves one as it is): the planner's
        yield_prob, safety_weight and decoding T (``inmp.model.planner``), the detection
        score threshold, E_g's fixed eval-mode weight, its dead-end cost (L, c) and progress
        reward w_p, E_r's w_r, margin h and lane width W, E_s's eval-mode margins (the SDV's
        across and along its heading, the actors'), and the actors' eval-mode keep_speed_prob
        of the sampler."""
        if yield_prob is not None:
            self.planner_cfg["yield_prob"] = float(yield_prob)
        if score_thresh is not None:
            self.detection_cfg["score_thresh"] = float(score_thresh)
        if goal_weight is not None:
            self.E_g.set_weight(goal_weight)
        if safety_weight is not None:
            self.planner_cfg["safety_weight"] = float(safety_weight)
        self.set_mbr("inference.", plan_mbr, prediction_mbr)
        if drivable_weight is not None:
            self.E_r.set_weight(drivable_weight)
        if drivable_margin is not None:
            self.E_r.set_margin(drivable_margin)
        if drivable_lane_width is not None:
            self.E_r.set_lane_width(drivable_lane_width)
        self.E_s.set_eval_margin(d_safe, d_lon, d_actors)
        self.E_g.set_dead_end(dead_end_length, dead_end_cost)
        if progress_weight is not None:
            self.E_g.set_progress(progress_weight)
        if keep_speed_prob is not None:  # range checked by inmp.closed_loop.modes
            self.sampler.eval_keep_speed_prob = float(keep_speed_prob)

    def use_training_energies(self) -> None:
        """Undo the eval-only knobs of ``set_inference`` (learned w_g, no progress reward, E_r
        off, E_s margins d_safe, argmin decoding, the training candidates), so that eval mode
        scores and picks candidates as training did: a frozen teacher's marginals and choices
        are then what it was trained to produce, whatever its eval keys."""
        self.E_g.set_weight(None)
        self.E_g.set_progress(0.0)
        self.E_r.set_weight(0.0)
        self.E_s.clear_eval_margin()
        self.mbr = dict(ARGMIN_DECODING)
        self.sampler.eval_keep_speed_prob = None

    def set_mbr(self, where: str, plan_mbr: float | None, prediction_mbr: float | None) -> None:
        """Eval mode's decoding temperatures (None leaves one as it is); ``where`` prefixes the
        key that a negative one is refused under."""
        for key, T in zip(ARGMIN_DECODING, (plan_mbr, prediction_mbr)):
            if T is not None:
                if T < 0:
                    raise ValueError(f"{where}{key}={T} must be >= 0 (0: argmin / argmax)")
                self.mbr[key] = float(T)

    def detection_nodes(self, batch: Batch, dets: Detections) -> Nodes:
        """Ego + the ``max_actors`` nearest detections (what the network plans against)."""
        order = _nearest(dets.boxes[..., :2], dets.valid, self.max_actors)
        take = order.clamp_min(0)
        B, N, F = batch.batch_size, self.max_actors, self.sampler.F
        none = torch.zeros(B, N, dtype=torch.bool, device=order.device)
        return _nodes(
            batch,
            gather_rows(dets.boxes, take),
            gather_rows(dets.cls, take),
            order >= 0,
            order,
            dets.boxes.new_zeros(B, N, F, 3),
            none,
            ego_gt=False,
        )

    def detect(
        self, cls_logits: torch.Tensor, reg: torch.Tensor, ego_speed: torch.Tensor, **overrides
    ) -> Detections:
        """Decoded detections of the head's outputs with ``detection_cfg`` (+ ``overrides``,
        e.g. the low score threshold AP is measured at); ego_speed [B] adds the SDV's velocity
        back where the anchors regress it relative (``AnchorConfig.vel_relative``)."""
        d = detect(
            cls_logits.float(),
            reg.float(),
            self.anchors,
            vel_scale=self.anchor_cfg.vel_scale,
            **{**self.detection_cfg, **overrides},
        )
        if self.anchor_cfg.vel_relative:
            d.boxes = shift_velocity(d.boxes, ego_speed, d.valid)
        return d

    def heads(
        self, F_b: torch.Tensor, ego_speed: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The detection head on F_b [B, C, X, Y] (+ a constant channel of the SDV's speed [B] /
        vel_scale where velocities are relative) -> (cls_logits, reg)."""
        if self.anchor_cfg.vel_relative:
            v = (ego_speed.to(F_b.dtype) / self.anchor_cfg.vel_scale).view(-1, 1, 1, 1)
            F_b = torch.cat([F_b, v.expand(-1, 1, *F_b.shape[2:])], 1)
        return self.head(F_b)

    def sdv_relative(
        self, boxes: torch.Tensor, ego_speed: torch.Tensor, valid: torch.Tensor
    ) -> torch.Tensor:
        """The boxes [B, M, 7] whose velocities the anchors regress: relative to the SDV's
        (``AnchorConfig.vel_relative``) or as they are."""
        if not self.anchor_cfg.vel_relative:
            return boxes
        return shift_velocity(boxes, -ego_speed, valid)

    def candidates(
        self,
        nodes: Nodes,
        generator: torch.Generator | Sequence[torch.Generator] | None = None,
        with_gt: bool = True,
        route: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """cand [B, V, K, F, 3] and U(tau_hat) [B, V, K] (GT at index 0) or None.

        ``generator``: one for the whole batch, or one per sample (B of them), so that a
        sample's candidates do not depend on its position in the batch. ``route``: the batch's
        route [B, R, P, 2]; its first lane is the SDV's reference with
        ``model.sampler.ego.follow_route`` (required then)."""
        path = None if route is None else route[:, 0]
        if isinstance(generator, Sequence):
            if len(generator) != nodes.state.shape[0]:
                raise ValueError(
                    f"candidates: {len(generator)} generators for a batch of "
                    f"{nodes.state.shape[0]}; pass one per sample or a single one"
                )
            state, cls = nodes.state.to(generator[0].device), nodes.cls.to(generator[0].device)
            cand = torch.cat(
                [
                    self.sampler.sample(
                        state[b : b + 1],
                        g,
                        cls[b : b + 1],
                        self.training,
                        None if path is None else path[b : b + 1].to(g.device),
                    )
                    for b, g in enumerate(generator)
                ]
            )
        else:
            gen_device = generator.device if generator is not None else nodes.state.device
            cand = self.sampler.sample(
                nodes.state.to(gen_device),
                generator,
                nodes.cls.to(gen_device),
                self.training,
                None if path is None else path.to(gen_device),
            )
        cand = cand.to(nodes.state.device, nodes.state.dtype)
        if not with_gt:
            return cand, None
        return insert_ground_truth(cand, nodes.gt, nodes.gt_valid, self.gt_threshold)

    def forward(
        self,
        batch: Batch,
        nodes: Nodes | None = None,
        cand: torch.Tensor | None = None,
        U_mask: torch.Tensor | None = None,
        generator: torch.Generator | Sequence[torch.Generator] | None = None,
        run_detection: bool | None = None,
        F_b: torch.Tensor | None = None,
        need_choice: bool = True,
    ) -> InmpOutput:
        """Training (nodes given, usually ``gt_nodes``) or inference (nodes from detections).
        ``F_b`` of an earlier forward on the same batch skips the encoder. ``need_choice=False``
        (a training forward whose loss does not use tau_0*, i.e. without L_DP) plans with f_NI:
        the marginals that L_P trains are the same, and f_I's K clamped LBP runs are skipped."""
        depth_logits = None
        if F_b is None:
            F_b, depth_logits = self.encode(batch, return_depth=True)
        cls_logits, reg = self.heads(F_b, batch.ego_speed)
        if run_detection is None:
            run_detection = nodes is None
        dets = self.detect(cls_logits, reg, batch.ego_speed) if run_detection else None
        if nodes is None:
            nodes = self.detection_nodes(batch, dets)
        if cand is None:
            cand, U_mask = self.candidates(
                nodes, generator, with_gt=bool(nodes.gt_valid.any()), route=batch.route
            )
        E_a = self.E_a(F_b, cand, nodes.state)
        sdv = []  # the student's own terms on node 0's unary: its past (E_h), the route (E_m)
        if self.E_h is not None:
            sdv.append(self.E_h(cand[:, 0], batch.ego_past, batch.ego_speed))
        if self.E_m is not None:
            actors = (nodes.state[:, 1:], nodes.valid[:, 1:], nodes.cls[:, 1:])
            sdv.append(self.E_m(cand[:, 0], batch.route, batch.ego_speed, actors))
        if sdv:
            E_0 = E_a[:, :1] + sum(sdv).to(E_a.dtype)[:, None]
            E_a = torch.cat([E_0, E_a[:, 1:]], 1)
        # ego_speed None: the safety violation scales with each SDV candidate's own speed
        E_s = self.E_s(cand, nodes.size, nodes.valid, nodes.cls, None)
        if self.E_x is not None:
            E_s = E_s + self.E_x(cand, nodes.valid, nodes.cls, self.sampler.dt).to(E_s.dtype)
        E_g = self.E_g(cand[:, 0], batch.route)
        E_r = self.E_r(cand[:, 0], batch.hd_map, batch.route)
        if E_r is not None:  # the SDV's unary beside E_g (eval mode, w_r > 0)
            E_g = E_g + E_r.to(E_g.dtype)
        cfg = self.planner_cfg if need_choice else {**self.planner_cfg, "mode": "non_interactive"}
        mbr = {} if self.training else self.mbr
        p = plan(E_a, E_s, E_g, nodes.valid, cand=cand, **mbr, **cfg)
        occ = self.occupancy(F_b) if self.occupancy is not None and self.training else None
        return InmpOutput(
            F_b, cls_logits, reg, nodes, cand, U_mask, E_a, E_s, E_g, p, dets, depth_logits, occ
        )


def _nodes(
    batch: Batch,
    boxes: torch.Tensor,
    cls: torch.Tensor,
    valid: torch.Tensor,
    source: torch.Tensor,
    fut: torch.Tensor,
    fut_ok: torch.Tensor,
    ego_gt: bool | torch.Tensor,
) -> Nodes:
    """Node 0 = the SDV at the origin with the batch's speed and size, then the actors.
    ``ego_gt``: whether the SDV's expert future is known (training) or not (inference), for
    the batch (bool) or per sample ([B] bool)."""
    B, dev = batch.batch_size, boxes.device
    ones = torch.ones(B, 1, dtype=torch.bool, device=dev)
    ego = torch.stack([torch.zeros_like(batch.ego_speed)] * 3 + [batch.ego_speed], -1)
    return Nodes(
        state=torch.cat([ego[:, None], box_state(boxes)], 1),
        size=torch.cat([batch.ego_size[:, None], boxes[..., 2:4]], 1),
        cls=torch.cat(
            [
                torch.full((B, 1), VEHICLE, device=dev),
                torch.where(valid, cls, torch.zeros_like(cls)),
            ],
            1,
        ),
        valid=torch.cat([ones, valid], 1),
        gt=torch.cat([batch.ego_future[:, None], fut], 1),
        gt_valid=torch.cat([ones & torch.as_tensor(ego_gt, device=dev).view(-1, 1), fut_ok], 1),
        source=source,
    )


def box_state(boxes: torch.Tensor) -> torch.Tensor:
    """(x, y, w, l, yaw, vx, vy) [..., 7] -> (x, y, yaw, speed) [..., 4]."""
    return torch.stack(
        [boxes[..., 0], boxes[..., 1], boxes[..., 4], torch.hypot(boxes[..., 5], boxes[..., 6])], -1
    )


def _nearest(xy: torch.Tensor, valid: torch.Tensor, n: int) -> torch.Tensor:
    """Indices [B, n] of the n nearest valid rows of xy [B, M, 2]; -1 pads."""
    B, M = valid.shape
    d = torch.linalg.vector_norm(xy, dim=-1).masked_fill(~valid, float("inf"))
    if M < n:
        d = torch.cat([d, d.new_full((B, n - M), float("inf"))], 1)
    dist, idx = d.topk(n, dim=1, largest=False)
    return torch.where(torch.isfinite(dist), idx, torch.full_like(idx, -1))


def gather_rows(t: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """Rows idx [B, n] of t [B, M, ...] (idx must be >= 0 and < M, or >= M padded with zeros)."""
    M = t.shape[1]
    safe = idx.clamp(max=M - 1)
    out = t.gather(1, safe.view(*safe.shape, *([1] * (t.dim() - 2))).expand(-1, -1, *t.shape[2:]))
    inside = (idx < M).view(*idx.shape, *([1] * (t.dim() - 2)))
    return torch.where(inside, out, torch.zeros_like(out))


__all__ = ["InmpNet", "InmpOutput", "Nodes"]
