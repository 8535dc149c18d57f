# @package _global_
# Ego-status floor: an MLP on the ego's past states, speed and one-hot command, no cameras.
# If a camera planner does not beat it, it is not using its images (arXiv 2312.03031).
defaults:
  - override /distill: no_teacher
stage: baseline
# checkpoint selection: baselines have no detection AP; lower planning L2 is better
monitor: val/plan_L2@4.0s
monitor_mode: min
callbacks:
  checkpoint:
    mode: min
data:
  flow: false
experiment_name: ego_mlp
baseline:
  name: ego_mlp
  hidden: 128
  scale: 10.0
  step_scale: 10.0
  dropout: 0.0
  loss: smooth_l1
