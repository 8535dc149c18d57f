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
sampler:
  num_candidates: 32
  future: 8
  dt: 0.5
anchors: {}
safety: {}
detection:
  score_thresh: 0.2
  max_det: 64
