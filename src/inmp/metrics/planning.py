"""Open-loop planning metrics: L2 to the expert's future and collision rate with GT futures.

Two L2 conventions, named apart because papers mix them:
- ``plan_L2@{t}s``: the displacement at the single step t (DSDNet / the paper's L2 style).
- ``plan_L2_avg@{t}s``: the mean of the per-step L2 over the steps up to t (ST-P3's "L2").

Collision: the plan's ego footprint (w across, l along the plan heading at each step) is
tested against every valid GT agent's future box at the same step with a separating-axis
test; ``plan_collision_rate@{t}s`` is the fraction of samples colliding at any step up to t.

``ego_constant_velocity`` is the plan L2's floor without any learning: straight ahead at the
ego's current speed (the t0 ego frame has the ego at the origin heading along +x).
"""

from __future__ import annotations

import torch
from torchmetrics import Metric

from inmp.core.boxes import boxes_overlap
from inmp.metrics._common import check_shape, horizon_name
from inmp.metrics.prediction import constant_velocity

# Below this step length (m) a 2-D plan keeps its previous heading: atan2 of ~0 is noise.
_MIN_STEP_FOR_HEADING = 1e-3


def headings_from_xy(xy: torch.Tensor) -> torch.Tensor:
    """Heading of each step of an ego plan that starts at the origin with yaw 0 (the t0 frame).

    xy: [B, F, 2] -> [B, F], the direction of travel into each step; a step shorter than
    1 mm keeps the previous heading.
    """
    prev = torch.cat([torch.zeros_like(xy[:, :1]), xy[:, :-1]], dim=1)
    step = xy - prev
    ang = torch.atan2(step[..., 1], step[..., 0])
    moving = step.norm(dim=-1) >= _MIN_STEP_FOR_HEADING
    out = torch.empty_like(ang)
    last = torch.zeros_like(ang[:, 0])
    for f in range(xy.shape[1]):
        last = torch.where(moving[:, f], ang[:, f], last)
        out[:, f] = last
    return out


def ego_constant_velocity(speed: torch.Tensor, num_steps: int, dt: float = 0.5) -> torch.Tensor:
    """The ego going straight along x at its current speed: speed [B] (m/s) -> [B, F, 2]."""
    boxes = speed.new_zeros(*speed.shape, 7)  # (x, y, w, l, yaw, vx, vy): at the origin, heading +x
    boxes[..., 5] = speed
    return constant_velocity(boxes, num_steps, dt)


class PlanningL2(Metric):
    """Open-loop L2 of the planned ego trajectory against the expert's future.

    update(plan [B, F, 2+], expert [B, F, 2+], valid [B, F] bool = all) with x, y first.
    compute() -> {"plan_L2@0.5s" ... per step, "plan_L2_avg@0.5s" ... running means}; see
    the module docstring for the two conventions. Steps without valid samples give NaN.
    """

    full_state_update = False
    is_differentiable = False
    higher_is_better = False

    def __init__(self, num_steps: int = 8, dt: float = 0.5, **kwargs) -> None:
        super().__init__(**kwargs)
        self.num_steps, self.dt = num_steps, dt
        self.add_state(
            "err_sum", default=torch.zeros(num_steps, dtype=torch.float64), dist_reduce_fx="sum"
        )
        self.add_state(
            "count", default=torch.zeros(num_steps, dtype=torch.float64), dist_reduce_fx="sum"
        )

    def update(
        self, plan: torch.Tensor, expert: torch.Tensor, valid: torch.Tensor | None = None
    ) -> None:
        b: dict[str, int] = {"F": self.num_steps}
        check_shape("plan", plan, ("B", "F", "2+"), b)
        check_shape("expert", expert, ("B", "F", "2+"), b)
        if valid is None:
            valid = torch.ones(b["B"], b["F"], dtype=torch.bool, device=plan.device)
        check_shape("valid", valid, ("B", "F"), b)
        v = valid.to(torch.bool)
        err = (plan[..., :2].double() - expert[..., :2].double()).norm(dim=-1)
        self.err_sum += (err * v).sum(0)
        self.count += v.sum(0)

    def compute(self) -> dict[str, torch.Tensor]:
        per_step = self.err_sum / self.count
        running = per_step.cumsum(0) / torch.arange(1, self.num_steps + 1, device=per_step.device)
        out = {f"plan_L2@{horizon_name(f, self.dt)}": per_step[f] for f in range(self.num_steps)}
        out.update(
            {f"plan_L2_avg@{horizon_name(f, self.dt)}": running[f] for f in range(self.num_steps)}
        )
        return out


class PlanCollisionRate(Metric):
    """Fraction of samples whose plan footprint overlaps a GT agent's future box.

    update(plan [B, F, 2 or 3] (x, y[, yaw]; headings from the path when yaw is absent),
    ego_size [B, 2] (w, l), agent_future [B, N, F, 3] (x, y, yaw), agent_future_valid
    [B, N, F] bool, agent_size [B, N, 2] (w, l), e.g. ``agent_boxes[..., 2:4]``).
    compute() -> {"plan_collision_rate": any step, "plan_collision_rate@{t}s": any step <= t}.
    """

    full_state_update = False
    is_differentiable = False
    higher_is_better = False

    def __init__(self, num_steps: int = 8, dt: float = 0.5, **kwargs) -> None:
        super().__init__(**kwargs)
        self.num_steps, self.dt = num_steps, dt
        self.add_state(
            "hits", default=torch.zeros(num_steps, dtype=torch.float64), dist_reduce_fx="sum"
        )
        self.add_state("total", default=torch.zeros((), dtype=torch.float64), dist_reduce_fx="sum")

    def update(
        self,
        plan: torch.Tensor,
        ego_size: torch.Tensor,
        agent_future: torch.Tensor,
        agent_future_valid: torch.Tensor,
        agent_size: torch.Tensor,
    ) -> None:
        b: dict[str, int] = {"F": self.num_steps}
        check_shape("plan", plan, ("B", "F", "2+"), b)
        check_shape("ego_size", ego_size, ("B", 2), b)
        check_shape("agent_future", agent_future, ("B", "N", "F", 3), b)
        check_shape("agent_future_valid", agent_future_valid, ("B", "N", "F"), b)
        check_shape("agent_size", agent_size, ("B", "N", 2), b)
        yaw = plan[..., 2] if plan.shape[-1] >= 3 else headings_from_xy(plan[..., :2])
        ego = torch.cat(
            [plan[..., :2], ego_size[:, None].expand(-1, b["F"], -1), yaw[..., None]], -1
        )
        agents = torch.cat(
            [
                agent_future[..., :2],
                agent_size[:, :, None].expand(-1, -1, b["F"], -1),
                agent_future[..., 2:3],
            ],
            -1,
        )
        hit = boxes_overlap(ego[:, None].double(), agents.double()) & agent_future_valid.to(
            torch.bool
        )
        ever = hit.any(dim=1).cummax(dim=1).values  # [B, F]: collided at some step <= f
        self.hits += ever.sum(0)
        self.total += b["B"]

    def compute(self) -> dict[str, torch.Tensor]:
        rate = self.hits / self.total
        out = {"plan_collision_rate": rate[-1]}
        out.update(
            {
                f"plan_collision_rate@{horizon_name(f, self.dt)}": rate[f]
                for f in range(self.num_steps)
            }
        )
        return out
