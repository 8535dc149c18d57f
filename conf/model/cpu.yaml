# The main job on 2 CPU cores (minutes): small timm backbones, 64 x 64 grid at 1 m.
preset: cpu
use_flow: false
image_size: [64, 176]
grid: {x_min: -32.0, x_max: 32.0, y_min: -32.0, y_max: 32.0, res: 1.0}
num_past: 5
map_channels: 4
bev:
  grad_frames: 1      # past frames lifted without autograd (2.5x faster steps on CPU)
head_hidden: 48
energy_hidden: 64
max_actors: 8
gt_threshold: 1.0
# The sampler prior is fitted to the embedded world (val windows, min over candidates of L2 at
# 4 s to the expert's future: 4.9 m with the NMP defaults, 1.4 m with these): highway traffic
# drifts little laterally (max_lat_accel 1 m/s^2) and rarely brakes hard; the SDV brakes on
# the ramp and accelerates into gaps, so it gets its own wider, mostly-accelerating prior.
sampler:
  num_candidates: 64
  future: 8
  dt: 0.5
  accel_range: [-2.0, 2.0]
  keep_speed_prob: 0.8
  max_lat_accel: 1.0
  stratified: true          # Latin hypercube over a node's candidates
  ego:
    accel_range: [-5.0, 3.0]
    keep_speed_prob: 0.1
    max_lat_accel: 1.0
# E_g's weight: goal_weight initialises the learned one (softplus), used in training;
# eval_goal_weight is the fixed w_g whenever the net plans in eval mode (validation, open and
# closed loop; null: the learned one). Trained at 1, w_g stays ~1 and the SDV leaves the ramp's
# bend (1.7 % SR, 97 % off road); run at 10 the same weights finish 52.5 % (n = 40,
# bench_goal_weight.py). Trained from 10, E_a learns to crawl against it: 0 % SR, 62.5 %
# timeouts, mean speed 9 m/s (n = 40, seeds 30000-30039). With the hedged planner (yield_prob
# 0.5) 10 pushes the SDV into the main lane at the ramp's end: main job C weights, paired on the
# same seeds, w_g 10 -> 3: SR 70.0 -> 87.5 %, collisions 27.5 -> 10.0 % (seeds 31000-31039, b 9,
# c 2, p 0.065); 62.5 -> 75.0 %, 27.5 -> 20.0 % (32000-32039, b 11, c 6, p 0.33); main job D
# weights (31000-31039): 55.0 -> 82.5 %, collisions 35.0 -> 17.5 % (b 12, c 1, p 0.0034).
goal_weight: 1.0
eval_goal_weight: 3.0
# velocities regressed as v / 10 (raw m/s were 91 % of the initial L_OR)
anchors:
  vel_scale: 10.0
safety: {}
detection:
  score_thresh: 0.2
  max_det: 64
