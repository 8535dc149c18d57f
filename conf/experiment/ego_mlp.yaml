# @package _global_
# Ego-status floor: an MLP on the ego's past states, speed and one-hot command, no cameras.
# If a camera planner does not beat it, it is not using its images (arXiv 2312.03031).
# It reads no pixel, so its batches skip decoding them (data.images=false) and it trains to
# convergence: 3000 steps of 64 (~10 min on 2 cores) instead of the camera models' 500 of 4,
# whose 2000 windows leave this MLP under-trained (docs/results.md, "An ego-status floor").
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
  images: false
  batch_size: 64
  synthetic:
    cache_size: 100   # every train episode in each loader worker: episodes are reloaded otherwise
trainer:
  max_steps: 3000
experiment_name: ego_mlp
baseline:
  name: ego_mlp
  hidden: 128
  scale: 10.0
  step_scale: 10.0
  dropout: 0.0
  loss: smooth_l1
  route: false        # true: also the route ahead (each lane's every route_stride-th point)
  route_stride: 4
