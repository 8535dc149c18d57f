"""Evaluation metrics of the paper's §4 as torchmetrics ``Metric``s (DDP-reducible states).

Detection AP (Table 1), prediction L2 / minMSD (Table 2), open-loop planning L2 / collision
rate, and closed-loop SR / RL / time aggregation (Table 3). Plain torch + torchmetrics.
"""

from inmp.metrics._common import MetricInputError
from inmp.metrics.closed_loop import ClosedLoopStats
from inmp.metrics.detection import DetectionAP, average_precision, greedy_match
from inmp.metrics.planning import PlanCollisionRate, PlanningL2, headings_from_xy
from inmp.metrics.prediction import (
    MinMSD,
    PredictionL2,
    VelocityError,
    constant_velocity,
    match_detections,
)

__all__ = [
    "ClosedLoopStats",
    "DetectionAP",
    "MetricInputError",
    "MinMSD",
    "PlanCollisionRate",
    "PlanningL2",
    "PredictionL2",
    "VelocityError",
    "average_precision",
    "constant_velocity",
    "greedy_match",
    "headings_from_xy",
    "match_detections",
]

# Paired comparison of two drivers on the same closed-loop episodes (plain numpy).
from inmp.metrics.paired import mcnemar_exact, paired_bootstrap_diff, wilson_interval  # noqa: E402

__all__ += ["mcnemar_exact", "paired_bootstrap_diff", "wilson_interval"]

# Floors of the open-loop metrics (``inmp.lit.evaluation.OpenLoopMetrics``).
from inmp.metrics.planning import ego_constant_velocity  # noqa: E402
from inmp.metrics.prediction import best_candidate, invert_index, random_candidate  # noqa: E402

__all__ += ["best_candidate", "ego_constant_velocity", "invert_index", "random_candidate"]
