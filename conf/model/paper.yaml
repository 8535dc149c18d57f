# The paper's network (§4.1): EfficientNet-B0 backbones, 128 x 352 images, 200 x 200 grid at
# 0.5 m, 41 depth bins 4-45 m (LSS), N = 16 actors, K = 100 candidates. Every key is an
# argument of inmp.model.inmp.InmpNet (or of the _target_ beside it); see cpu.yaml. Points
# lifted per frame: 6 * 41 * 8 * 22 = 43296.
defaults:
  - _schema
  - _self_
_target_: inmp.model.inmp.InmpNet
bev:                    # F_b (§3.1): inmp.model.bev.BevConfig
  _target_: inmp.model.bev.BevConfig
  grid: {_target_: inmp.core.grid.BevGrid, x_min: -50.0, x_max: 50.0, y_min: -50.0, y_max: 50.0, res: 0.5}
  image_size: [128, 352]
  num_cameras: 6
  num_past: 5
  depth: [4.0, 45.0, 1.0]   # d_min, d_max (exclusive), d_step of the depth set D
  z_bounds: [-10.0, 10.0]
  stride: 16
  context_channels: 64
  fuse_channels: 512
  bev_channels: 64
  image_backbone: efficientnet_b0
  flow_backbone: efficientnet_b0
  map_backbone: efficientnet_b0
  use_flow: false           # true: the teacher INMP-T (flow features lifted beside f)
  flow_scale: 10.0
  map_channels: 4
  map_feature_channels: 64
  map_stride: 4
  pretrained: false
  weights_path: null
  channels_last: false
  cache_size: 64
  grad_frames: null         # past frames lifted with autograd (null: all)
  temporal_dilations: [1, 1]   # the temporal fusion's 3x3 convs (inmp.model.temporal)
  temporal_frames: world      # past maps the fusion sees: world (warped to t0) | ego (unwarped: motion relative to the SDV) | both
anchors:                # §3.2: inmp.model.detection.AnchorConfig
  _target_: inmp.model.detection.AnchorConfig
  sizes: [[1.9, 4.5, 0.0], [1.9, 4.5, 1.5707963267948966], [0.7, 0.7, 0.0]]   # (w, l, yaw)
  pos_iou: [0.5, 0.3]
  neg_iou: [0.35, 0.15]
  vel_scale: 1.0
  vel_relative: false
sampler:                # §3.3: inmp.model.sampler.TrajectorySampler
  _target_: inmp.model.sampler.TrajectorySampler
  num_candidates: 100       # K per node
  future: 8                 # F steps of dt seconds
  dt: 0.5
  accel_range: [-5.0, 5.0]
  keep_speed_prob: 0.8
  max_curvature: 0.3
  max_lat_accel: 4.0
  max_speed: 40.0
  kind_probs: [0.2, 0.4, 0.4]   # lines, arcs, Euler spirals
  ped_accel_range: [-1.0, 1.0]
  ped_max_curvature: 1.0
  ped_max_speed: 3.0
  substeps: 10
  stratified: false         # true: Latin hypercube over a node's candidates
  ego: null                 # node 0's overrides of the fields above (see cpu.yaml)
  eval_keep_speed_prob: null   # the actors' keep_speed_prob in eval mode (null: keep_speed_prob; see cpu.yaml)
unary: {hidden: 128, rel_scale: 20.0, kinematic: true, lon_scale: 5.0, lat_scale: 2.0, yaw_scale: 0.2, speed_scale: 20.0, context: 0, context_pool: 4, node_feature: false}   # E_a (context, node_feature: beyond the paper, inmp.model.energy.UnaryEnergy)
safety: {d_safe: 1.0, w_collision: 1.0, w_distance: 0.1, n_circles: 3, max_elems: 16777216, eval_d_safe: null, eval_d_lon: null, eval_d_actors: null}   # E_s (eval_*: its margins in eval mode, inmp.model.energy.SafetyEnergy)
interaction: {hidden: 0, reach: 25.0, lon_scale: 20.0, lat_scale: 4.0, speed_scale: 10.0}   # E_x, learned SDV-actor pairwise energy beside E_s (inmp.model.interaction, beyond the paper; hidden 0: none)
ego_history: {hidden: 0, lon_scale: 5.0, lat_scale: 2.0, yaw_scale: 0.2, lateral: true}   # E_h, learned energy of the SDV's candidates given its past poses (inmp.model.ego_history, beyond the paper; hidden 0: none)
route_ahead: {hidden: 0, lat_scale: 2.0, length_scale: 50.0, lon_scale: 5.0, yaw_scale: 0.2, speed_scale: 20.0, stream: false, gaps: false}   # E_m, learned energy of the SDV's candidates given the route ahead (inmp.model.route_ahead, beyond the paper; hidden 0: none); stream: also the main lane's traffic; gaps: where each candidate sits in its gap
eval_plan_mbr: 0.0         # T > 0: tau_0* by minimum Bayes risk in eval mode (inmp.model.planner, beyond the paper; 0: argmin)
eval_prediction_mbr: 0.0   # T > 0: the actors' predictions by minimum Bayes risk in eval mode (0: argmax)
detection: {score_thresh: 0.3, nms_iou: 0.2, max_det: 100, pre_nms_topk: 1000}   # inference decoding
head_hidden: 64
occupancy_hidden: 0      # dense BEV occupancy + velocity head (inmp.model.occupancy, beyond the paper; 0: none)
max_actors: 16            # N
gt_threshold: 1.0         # radius (m) of U(tau_hat), the candidates L_P skips
# E_g: init of the learned w_g (training); fixed w_g in eval mode (null: the learned one; see cpu.yaml)
goal_weight: 1.0
eval_goal_weight: null
goal: {dead_end_length: 60.0, dead_end_cost: 0.0, eval_progress_weight: 0.0}   # E_g's dead-end cost on a route of lanes and eval-mode progress reward (inmp.model.goal, beyond the paper; 0: none)
drivable_weight: 0.0       # w_r of E_r, the SDV's off-road energy in eval mode (inmp.model.drivable; beyond the paper)
drivable_margin: 0.0       # h (m) of E_r: the road must also go on h to either side of each waypoint (0: the waypoint only)
drivable_lane_width: 0.0   # W (m) of E_r: beyond the raster, the route's lanes +- W / 2 are the road (0: not judged)
