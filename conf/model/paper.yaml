# The paper's network (§4.1): EfficientNet-B0 backbones, 128 x 352 images, 200 x 200 grid at
# 0.5 m, 41 depth bins 4-45 m (LSS), N = 16 actors, K = 100 candidates.
preset: paper
use_flow: false
image_size: [128, 352]
grid: {x_min: -50.0, x_max: 50.0, y_min: -50.0, y_max: 50.0, res: 0.5}
num_past: 5
map_channels: 4
bev: {}
head_hidden: 64
energy_hidden: 128
max_actors: 16
gt_threshold: 1.0
sampler:
  num_candidates: 100
  future: 8
  dt: 0.5
anchors: {}
safety: {}
detection:
  score_thresh: 0.3
  max_det: 100
# E_g: init of the learned w_g (training); fixed w_g in eval mode (null: the learned one; see cpu.yaml)
goal_weight: 1.0
eval_goal_weight: null
