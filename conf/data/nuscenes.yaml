# nuScenes through the official devkit (pip extra `nuscenes`): `python -m inmp.train data=nuscenes`.
# dataroot holds v1.0-trainval/ (the 13 tables), samples/CAM_*/ and maps/ (+ maps/expansion/*.json).
# Windows: keyframes (2 Hz) with 5 past / 8 future keyframes in the same scene; the rest are skipped.
_target_: inmp.data.InmpDataModule
source: nuscenes
image_size: ${model.bev.image_size}   # [H, W] the images are resized to (the network preset's)
grid:
  x_min: ${model.bev.grid.x_min}
  x_max: ${model.bev.grid.x_max}
  y_min: ${model.bev.grid.y_min}
  y_max: ${model.bev.grid.y_max}
  res: ${model.bev.grid.res}
window:
  past: ${model.bev.num_past}
  future: ${model.sampler.future}
  max_agents: 32
  route_points: 20
  route_spacing: 3.0
  agent_margin: 2.0
flow: false                 # the teacher's configs set true (DIS backward flow, computed per sample)
flow_preset: ultrafast
batch_size: 8               # GLOBAL batch size (split over devices)
num_workers: 4
pin_memory: false
persistent_workers: true
seed: 0
nuscenes:                   # kwargs of inmp.data.nuscenes.NuScenesDataset (split and flow come from the datamodule)
  dataroot: ${oc.env:NUSCENES_ROOT,/data/nuscenes}
  version: v1.0-trainval
  splits: {train: train, val: val, test: val}   # datamodule split -> devkit split (nuScenes test has no labels)
  image_size: ${..image_size}
  grid: ${..grid}
  window: ${..window}
  flow_preset: ${..flow_preset}
  map_layers: [drivable, lane_lines, junction, walkway]
  command_threshold: 2.0    # m of lateral displacement at +4 s for left / right
  ego_centre_offset: 1.5    # rear axle (nuScenes ego origin) -> vehicle centre, m
  ego_size: [1.85, 4.084]   # (w, l) of the Renault Zoe, m
  min_visibility: 1
