# Tests / smoke runs: a few short episodes (use with model=tiny: 32x88 images, 32x32 grid).
defaults:
  - synthetic
  - _self_

window: {stride: 1, max_agents: 8, route_points: 20, route_spacing: 3.0, route_branches: 3, agent_margin: 2.0}
batch_size: 2
num_workers: 0
persistent_workers: false
synthetic:
  worlds:
    - {scenario: merge, duration_s: 8.0, vehicles: 16, pedestrians: 4}
    - {scenario: highway, duration_s: 8.0, vehicles: 16, pedestrians: 4, lanes: 2, target_lane: 0}
  world_weights: [0.5, 0.5]
  splits: {train: [0, 3], val: [10000, 2], test: [20000, 2]}
  gen_workers: 1
  cache_size: 4
