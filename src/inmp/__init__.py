"""inmp: end-to-end Interactive Neural Motion Planner with optical-flow distillation.

Implements Wang et al., "End-to-End Interactive Prediction and Planning with Optical Flow
Distillation for Autonomous Driving" (CVPRW 2021). See README.md for the entry points.
"""

__version__ = "0.1.0"

# Class ids shared by every data source, model head and metric (0 is background / padding).
BACKGROUND, VEHICLE, PEDESTRIAN = 0, 1, 2
CLASS_NAMES = {VEHICLE: "vehicle", PEDESTRIAN: "pedestrian"}
