# Tests: a forward + backward in seconds on CPU.
preset: tiny
use_flow: false
image_size: [32, 88]
grid: {x_min: -24.0, x_max: 24.0, y_min: -24.0, y_max: 24.0, res: 1.5}
num_past: 5
map_channels: 4
bev: {}                 # any inmp.model.bev.BevConfig field
head_hidden: 16
energy_hidden: 32
max_actors: 4
gt_threshold: 1.0
sampler:
  num_candidates: 12
  future: 8
  dt: 0.5
anchors: {}             # inmp.model.detection.AnchorConfig fields
safety: {}              # inmp.model.energy.SafetyEnergy fields
detection:
  score_thresh: 0.2
  max_det: 32
# E_g: init of the learned w_g (training); fixed w_g in eval mode (null: the learned one; see cpu.yaml)
goal_weight: 1.0
eval_goal_weight: null
