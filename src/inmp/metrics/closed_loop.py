"""Closed-loop statistics over driven episodes (paper §4.3, Table 3).

- SR, success rate: successful episodes / all episodes (success = goal reached in time with
  no collision and without leaving the road).
- RL, right-lane rate: time on the route's lanes / driving time, pooled over all episodes
  (a time-weighted ratio, so long episodes weigh more, as "proportion of the period").
- Time: inference time per planning step, median and 90th percentile over all steps.

This module only aggregates episode records; the simulator loop that produces them lives in
``inmp.closed_loop``.
"""

from __future__ import annotations

from typing import Mapping, Sequence

import torch
from torchmetrics import Metric

from inmp.metrics._common import MetricInputError

_FLAGS = ("success", "collision", "offroad", "timeout")
_KEYS = _FLAGS + ("on_route_time", "drive_time", "plan_times")


class ClosedLoopStats(Metric):
    """Aggregates episode records into SR, RL, failure rates and planning-time statistics.

    update(episodes): one record or a sequence of records, each a mapping with
    success, collision, offroad, timeout (bool), on_route_time, drive_time (seconds,
    0 <= on_route_time <= drive_time) and plan_times (list of seconds per planning step).

    compute() -> {"SR", "RL", "collision_rate", "offroad_rate", "timeout_rate" (fractions in
    [0, 1]), "time_median", "time_p90", "time_mean" (seconds; NaN without any plan time),
    "episodes"}.
    """

    full_state_update = False
    is_differentiable = False
    higher_is_better = True

    def __init__(self, **kwargs) -> None:
        super().__init__(**kwargs)
        for name in ("episodes",) + _FLAGS + ("on_route_time", "drive_time"):
            self.add_state(name, default=torch.zeros((), dtype=torch.float64), dist_reduce_fx="sum")
        # Stored in the metric's dtype: torchmetrics gathers an empty rank's list as that dtype.
        self.add_state("plan_times", default=[], dist_reduce_fx="cat")

    def update(self, episodes: Mapping | Sequence[Mapping]) -> None:
        for i, ep in enumerate([episodes] if isinstance(episodes, Mapping) else episodes):
            missing = [k for k in _KEYS if k not in ep]
            if missing:
                raise MetricInputError(f"ClosedLoopStats: episode record {i} lacks {missing}")
            on_route, drive = float(ep["on_route_time"]), float(ep["drive_time"])
            if not 0.0 <= on_route <= drive * (1 + 1e-9):
                raise MetricInputError(
                    f"ClosedLoopStats: episode {i} has on_route_time={on_route}, "
                    f"drive_time={drive}; need 0 <= on_route_time <= drive_time"
                )
            if ep["success"] and any(ep[k] for k in ("collision", "offroad", "timeout")):
                raise MetricInputError(
                    f"ClosedLoopStats: episode {i} is marked success together with a failure flag"
                )
            self.episodes += 1
            for k in _FLAGS:
                setattr(self, k, getattr(self, k) + bool(ep[k]))
            self.on_route_time += on_route
            self.drive_time += drive
            self.plan_times.append(
                torch.as_tensor(list(ep["plan_times"]), dtype=self.dtype, device=self.device)
            )

    def compute(self) -> dict[str, torch.Tensor]:
        times = self.plan_times
        if isinstance(times, list):
            times = torch.cat(times) if times else torch.zeros(0, device=self.device)
        times = times.double()
        nan = torch.tensor(float("nan"), dtype=torch.float64, device=times.device)
        q = (
            times.quantile(times.new_tensor([0.5, 0.9]))
            if times.numel()
            else torch.stack([nan, nan])
        )
        return {
            "SR": self.success / self.episodes,
            "RL": self.on_route_time / self.drive_time,
            "collision_rate": self.collision / self.episodes,
            "offroad_rate": self.offroad / self.episodes,
            "timeout_rate": self.timeout / self.episodes,
            "time_median": q[0],
            "time_p90": q[1],
            "time_mean": times.mean() if times.numel() else nan,
            "episodes": self.episodes,
        }
