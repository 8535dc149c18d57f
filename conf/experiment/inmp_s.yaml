# @package _global_
# INMP-S: the real-time student distilled from a frozen INMP-T with L^S (§3.4-3.5).
# The teacher's forward needs flow during training; evaluation of the student does not.
stage: student
experiment_name: inmp_s
model:
  bev:
    use_flow: false
