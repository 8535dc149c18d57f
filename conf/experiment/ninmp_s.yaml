# @package _global_
# NINMP-S: the distilled student planning with f_NI (unconditioned predictions, §4.3).
defaults:
  - override /planner: non_interactive
stage: student
experiment_name: ninmp_s
model:
  bev:
    use_flow: false
