# @package _global_
# INMP-S-ND: the student trained without distillation (Tables 1-3), no teacher, no flow.
defaults:
  - override /distill: no_teacher
stage: student
experiment_name: inmp_s_nd
model:
  bev:
    use_flow: false
data:
  flow: false
