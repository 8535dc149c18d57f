# @package _global_
# VTP (Cai et al. 2019, vision-based trajectory planning), Table 3: the CIL CNN on each of the
# T past front frames, an LSTM over time, + speed, command branches regressing F waypoints.
defaults:
  - override /distill: no_teacher
  - override /sdv_prior: none
stage: baseline
# checkpoint selection: baselines have no detection AP; lower planning L2 is better
monitor: val/plan_L2@4.0s
monitor_mode: min
callbacks:
  checkpoint:
    mode: min
data:
  flow: false
experiment_name: vtp
baseline:
  name: vtp
  backbone: mobilenetv3_small_100
  stride: 16
  feat_dim: 128
  speed_dim: 32
  hidden: 128                       # also the LSTM's width
  branch_hidden: 64
  scale: 10.0
  step_scale: 10.0
  dropout: 0.0
  loss: smooth_l1
