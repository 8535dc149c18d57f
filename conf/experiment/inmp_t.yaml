# @package _global_
# INMP-T: the teacher, with the optical-flow branch (paper §3.1), trained with L^T (§3.5).
defaults:
  - override /distill: no_teacher
  - override /sdv_prior: none
stage: teacher
experiment_name: inmp_t
model:
  bev:
    use_flow: true
data:
  flow: true
