# @package _global_
# CIL (Codevilla et al. 2018), Table 3: a CNN on the front image at t0 + the ego speed, one
# output branch per high-level command. Outputs F waypoints (not controls) so every planner
# shares the closed-loop tracker (inmp.model.baselines). Of the model group only bev.image_size,
# bev.num_past and sampler.future / dt are read.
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
experiment_name: cil
baseline:
  name: cil
  backbone: mobilenetv3_small_100   # timm, no pretrained weights
  stride: 16                        # pooled levels at reductions 16 and 32
  feat_dim: 128
  speed_dim: 32
  hidden: 128
  branch_hidden: 64
  scale: 10.0                       # inputs: m and m/s divided by it
  step_scale: 10.0                  # m per 0.5 s step; waypoints = cumsum(output * it)
  dropout: 0.0
  loss: smooth_l1                   # l1 | smooth_l1, against ego_future[..., :2]
