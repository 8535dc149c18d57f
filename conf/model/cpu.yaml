# The main job on 2 CPU cores (minutes): small timm backbones, 64 x 64 grid at 1 m.
# Every key is an argument of inmp.model.inmp.InmpNet (or of the _target_ beside it); the
# schema (inmp.jobs.schema) rejects a misspelt or a missing one. Points lifted per frame
# (cameras x depth bins x feature cells): 6 * 32 * 8 * 22 = 33792.
defaults:
  - _schema
  - _self_
_target_: inmp.model.inmp.InmpNet
bev:                    # F_b (§3.1): inmp.model.bev.BevConfig
  _target_: inmp.model.bev.BevConfig
  grid: {_target_: inmp.core.grid.BevGrid, x_min: -32.0, x_max: 32.0, y_min: -32.0, y_max: 32.0, res: 1.0}
  image_size: [64, 176]
  num_cameras: 6
  num_past: 5
  depth: [2.0, 34.0, 1.0]   # d_min, d_max (exclusive), d_step of the depth set D
  z_bounds: [-10.0, 10.0]
  stride: 8
  context_channels: 32
  fuse_channels: 64
  bev_channels: 48
  image_backbone: mobilenetv3_small_100
  flow_backbone: mobilenetv3_small_050
  map_backbone: mobilenetv3_small_050
  use_flow: false           # true: the teacher INMP-T (flow features lifted beside f)
  flow_scale: 10.0
  map_channels: 4
  map_feature_channels: 16
  map_stride: 2
  pretrained: false
  weights_path: null
  channels_last: false
  cache_size: 64
  grad_frames: 1            # past frames lifted without autograd (2.5x faster steps on CPU)
  temporal_dilations: [1, 1]   # the temporal fusion's 3x3 convs (inmp.model.temporal)
  temporal_frames: world      # past maps the fusion sees: world (warped to t0) | ego (unwarped: motion relative to the SDV) | both
anchors:                # §3.2: inmp.model.detection.AnchorConfig
  _target_: inmp.model.detection.AnchorConfig
  sizes: [[1.9, 4.5, 0.0], [1.9, 4.5, 1.5707963267948966], [0.7, 0.7, 0.0]]   # (w, l, yaw)
  pos_iou: [0.5, 0.3]
  neg_iou: [0.35, 0.15]
  vel_scale: 10.0           # velocities regressed as v / 10 (raw m/s were 91 % of the initial L_OR)
  vel_relative: false       # true: regressed relative to the SDV (beyond the paper, inmp.model.detection)
# The sampler prior is fitted to the embedded world (val windows, min over candidates of L2 at
# 4 s to the expert's future: 4.9 m with the NMP defaults, 1.4 m with these): highway traffic
# drifts little laterally (max_lat_accel 1 m/s^2) and rarely brakes hard; the SDV brakes on
# the ramp and accelerates into gaps, so it gets its own wider, mostly-accelerating prior.
sampler:                # §3.3: inmp.model.sampler.TrajectorySampler
  _target_: inmp.model.sampler.TrajectorySampler
  num_candidates: 64        # K per node
  future: 8                 # F steps of dt seconds
  dt: 0.5
  accel_range: [-2.0, 2.0]
  keep_speed_prob: 0.8
  max_curvature: 0.3
  max_lat_accel: 1.0
  max_speed: 40.0
  kind_probs: [0.2, 0.4, 0.4]   # lines, arcs, Euler spirals
  ped_accel_range: [-1.0, 1.0]
  ped_max_curvature: 1.0
  ped_max_speed: 3.0
  substeps: 10
  stratified: true          # Latin hypercube over a node's candidates
  # node 0's overrides of the fields above. accel_range [-5, 3] -> [-4, 2] (the SDV rarely
  # accelerates harder than 2 m/s^2): best candidate L2 @4 s 1.47 -> 1.38 m, plan L2 5.69 ->
  # 5.34 m (one run each, main jobs Y / Z), closed loop unchanged (Z vs Y, seeds 30000-30039 +
  # 46000-46039, n = 80: 96.3 vs 96.3 %, 3 / 3, p = 1.0; collisions 1 vs 3)
  ego:
    accel_range: [-4.0, 2.0]
    keep_speed_prob: 0.1
    max_lat_accel: 1.0
    # true: curvatures sampled around the route's own (beyond the paper; needed by a fast SDV in
    # the ramp's bend, docs/results.md "The SDV's candidates along its route"; off: not adopted)
    follow_route: false
  # the actors' keep_speed_prob in eval mode only (E_a scores any candidate, no weight changes):
  # their detected velocity is off by ~1.7 m/s, so 80 % kept speeds hold the set at the wrong
  # one. 0.5 on main job Z (val, 380 windows): matched prediction 7.280 -> 7.025 m (floor 7.187),
  # GT actors 2.773 -> 2.480 m, plan 5.334 -> 5.233 m (0.2: 7.100 / 2.749 / 5.126 m); closed
  # loop the same (30000, 46000, 47000 x 40: 90.8 vs 91.7 %, 5 / 6, p = 1.0; docs/results.md,
  # "The actors' candidates at inference"). null: keep_speed_prob
  eval_keep_speed_prob: 0.5
unary: {hidden: 64, rel_scale: 20.0, kinematic: true, lon_scale: 5.0, lat_scale: 2.0, yaw_scale: 0.2, speed_scale: 20.0, context: 0, context_pool: 4, node_feature: false}   # E_a (context, node_feature: beyond the paper, inmp.model.energy.UnaryEnergy)
# E_s; eval_*: its margins in eval mode (inmp.model.energy.SafetyEnergy, beyond the paper;
# null: d_safe). Main job F's weights, learned perception, 200 paired closed-loop episodes (seeds
# 30000-34000, 5 x 40): eval_d_safe = eval_d_actors = 2 with drivable_weight 10 -> collisions
# 22.0 -> 15.0 % (b 25, c 11, McNemar p 0.029), SR 77.0 -> 77.0 %; the SDV's margin only
# (eval_d_actors null) 17.5 %, SR 75.5 %; without E_r the SDV leaves the road in the ramp's bend
# (seeds 32000: 10 of 40); along the heading only (eval_d_lon 3) 65.0 % SR on seeds 32000 vs
# 80.0 % (docs/results.md).
safety: {d_safe: 1.0, w_collision: 1.0, w_distance: 0.1, n_circles: 3, max_elems: 16777216, eval_d_safe: 2.0, eval_d_lon: null, eval_d_actors: 2.0}
interaction: {hidden: 0, reach: 25.0, lon_scale: 20.0, lat_scale: 4.0, speed_scale: 10.0}   # E_x, learned SDV-actor pairwise energy beside E_s (inmp.model.interaction, beyond the paper; hidden 0: none)
ego_history: {hidden: 0, lon_scale: 5.0, lat_scale: 2.0, yaw_scale: 0.2, lateral: true}   # E_h, learned energy of the SDV's candidates given its past poses (inmp.model.ego_history, beyond the paper; hidden 0: none); lateral false: speed history only
route_ahead: {hidden: 0, lat_scale: 2.0, length_scale: 50.0, lon_scale: 5.0, yaw_scale: 0.2, speed_scale: 20.0, stream: false, gaps: false}   # E_m, learned energy of the SDV's candidates given the route ahead (inmp.model.route_ahead, beyond the paper; hidden 0: none); stream: also the main lane's traffic; gaps: where each candidate sits in its gap
# tau_0* by minimum Bayes risk in eval mode (beyond the paper; 0: argmin). Z at T 2: open-loop
# plan L2 @4 s 5.334 -> 4.909 m, but closed loop (30000 / 46000 at 28 cars, 47000 at 32, n = 120
# paired) 91.7 -> 79.2 % SR (only argmin 20, only T 2 5, McNemar p = 0.004): a plan that averages
# merging and yielding does neither
eval_plan_mbr: 0.0
# the actors' point predictions by minimum Bayes risk in eval mode (inmp.model.planner, beyond the
# paper; 0: argmax). tau_0* is chosen before and without them, so the closed loop is unchanged.
# Main job Z, open loop (380 val windows), argmax -> T 1: prediction L2 @4 s on matched agents
# 7.464 -> 7.280 m, GT actors 3.223 -> 2.773 m; T 2 (a flattened p): 7.779 m.
eval_prediction_mbr: 1.0
detection: {score_thresh: 0.2, nms_iou: 0.2, max_det: 64, pre_nms_topk: 1000}   # inference decoding
head_hidden: 48
occupancy_hidden: 0      # dense BEV occupancy + velocity head (inmp.model.occupancy, beyond the paper; 0: none)
max_actors: 8             # N
gt_threshold: 1.0         # radius (m) of U(tau_hat), the candidates L_P skips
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
# E_g's dead-end cost on a route of lanes (inmp.model.goal, beyond the paper; 0: none): a
# waypoint in the last 60 m of a lane that ends pays up to 8 m, so waiting at the ramp's end
# is not free; trained with it (main job Q) the plan L2 @4 s is 5.11 m vs 6.13 on the fixed route
# eval_progress_weight: E_g's eval-mode progress reward w_p (per m the plan's last waypoint lies
# ahead; an eval-only key, no weight depends on it). 0 -> 0.05 on main job S's weights (seeds
# 30000-30039 + 31000-31039, n = 80 paired): SR 75.0 -> 86.2 % (b 4, c 13, McNemar p 0.049),
# timeouts 13 -> 0. 0.05 -> 0.1 on the density-mix weights (main jobs X and Y, default merge,
# seeds 35000-35029, 40000-40039, 30000-30039, 46000-46039, n = 150 paired): only 0.1 finished
# 22, only 0.05 7 (p 0.008), timeouts 17 -> 2, collisions 10 -> 8, off road 0 -> 2. Its cost:
# denser traffic than the default, 32 cars (47000-47039): Y 50.0 vs 52.5 % (6 / 7, p 1.0), Z
# 65.0 vs 85.0 % (0 / 8, p 0.008; collisions 8 vs 3, off road 6 vs 1); open-loop plan L2 @4 s
# 5.35 -> 5.69 m (Y). 0.15 cuts the ramp's bend (docs/results.md)
goal: {dead_end_length: 60.0, dead_end_cost: 8.0, eval_progress_weight: 0.1}
# w_r of E_r, the SDV's off-road energy in eval mode (inmp.model.drivable; beyond the paper; 0:
# off). 60 since the route of lanes: at 10, 39 of 200 closed-loop episodes of main job Q cut the
# ramp's bend toward the target lane (SR 68.0 %); at 60, 1 of 120 (SR 83.3 %; docs/results.md)
drivable_weight: 60.0
# h and W of E_r (m; inmp.model.drivable): the road on either side of each waypoint, and the
# route's lanes as the road beyond the 32 m raster (0, 0: the waypoint, inside the raster only).
# h = the SDV's half width (1.9 m / 2): at 0 a candidate that merges at the ramp's very end
# looked drivable, and w_p 0.1 drove Z off the ramp's end in 6 of 40 episodes at 32 cars; with
# h 0.95, Z / Y at 32 cars (47000-47039) 85.0 / 52.5 % vs 65.0 / 50.0 % (9 / 1, p 0.021; 7 / 6),
# the default merge (30000 + 46000, n 80 each) 95.0 / 97.5 vs 96.3 / 96.3 % (2 / 3; 2 / 1);
# over the 240 only h 0.95 finished 20, only h 0 11 (p 0.15), off road 11 -> 3 (docs/results.md)
drivable_margin: 0.95
drivable_lane_width: 0.0
