# The embedded world (default dataset): merge episodes (the paper's showcase) plus highway lane
# changes, rendered into a nuScenes-like 6-camera rig. Episodes are cached under cache_dir keyed
# by a hash of everything under `synthetic` (minus splits / workers) + image_size + grid.
_target_: inmp.data.InmpDataModule
source: synthetic
cache_dir: ${paths.cache_dir}
image_size: ${model.bev.image_size}   # [H, W] of the stored camera frames (the network preset's)
grid:  # BEV grid of the map raster (inmp.core.grid), as the network's
  x_min: ${model.bev.grid.x_min}
  x_max: ${model.bev.grid.x_max}
  y_min: ${model.bev.grid.y_min}
  y_max: ${model.bev.grid.y_max}
  res: ${model.bev.grid.res}
window:
  past: ${model.bev.num_past}       # T past frames at 2 Hz (t0 - 2 s .. t0): the network's
  future: ${model.sampler.future}  # F future steps at 0.5 s (4 s): the sampler's horizon
  stride: 1                     # 2 Hz frames between successive windows
  max_agents: 32                # N agents kept (nearest first), padded
  route_points: 40              # P route points (longer than 4 s at 28 m/s, or E_g rewards braking) ...
  route_spacing: 3.0            # ... every 3 m ahead
  route_branches: 3             # R lanes of the route per window (world route_lanes: the lanes it allows)
  agent_margin: 2.0             # m beyond the grid within which agents are kept
flow: false                     # teacher: true (backward DIS flow, cached on first use)
flow_preset: ultrafast          # ultrafast | fast | medium
batch_size: 4                   # GLOBAL batch size (divided by the world size)
num_workers: 2
pin_memory: false
persistent_workers: true
seed: 0                         # shuffling seed
synthetic:
  # route_lanes: the planner's route is every lane the route allows (the ramp to its end and
  # the target lane), not a path that changes lanes at a fixed place, so E_g leaves *when* to
  # merge to the cost; with E_g's dead-end cost (model.goal) the open-loop plan L2 @4 s drops
  # 6.13 -> 5.11 m (main jobs P / Q, docs/results.md); closed-loop evaluation follows it
  # (closed_loop.route_lanes: null)
  worlds:
    - {scenario: merge, route_lanes: true}
    - {scenario: merge, vehicles: 28, cooperative_prob: 0.3, route_lanes: true}
    # denser than any evaluation default: trained on 28-car worlds only, U's detector broke at
    # 32 cars (held out: 25.0 % SR, 62.5 % collisions; GT perception 87.5 %); with this world
    # main job W 77.5 % / 17.5 % there (docs/results.md)
    - {scenario: merge, vehicles: 36, route_lanes: true}
    - {scenario: highway, lanes: 3, target_lane: 0, route_lanes: true}
  world_weights: [0.3, 0.2, 0.2, 0.3]
  weathers: [clear_day, rain_day, clear_sunset, rain_sunset]
  codec: jpg                    # jpg (small) | png (lossless)
  jpeg_quality: 90
  splits:                       # [first seed, count]
    train: [0, 80]
    val: [10000, 16]
    test: [20000, 16]
  # beyond the paper: extra train episodes whose SDV is driven by a data driver of
  # inmp.world.expert.DRIVERS (close: tailgates and hugs the lane's left edge; careless: no gap
  # acceptance), in a store of their own. They train every term except the SDV's L_P (their
  # SDV future is not an expert's). Why: in the expert's episodes no car ever comes within
  # 3.5 m beside the SDV or 9 m ahead in its lane, where the student's closed-loop collisions
  # happen. null: none; e.g. {driver: close, seeds: [40000, 40]}
  extra_train: null
  gen_workers: 2                # processes generating episodes / flow
  cache_size: 16                # episodes kept in memory per DataLoader worker
