checkpoint:
  _target_: lightning.pytorch.callbacks.ModelCheckpoint
  dirpath: ${paths.output_dir}/checkpoints
  filename: "best-{step}"
  monitor: ${monitor}
  mode: ${monitor_mode}
  save_last: true
  save_top_k: 1
  auto_insert_metric_name: false
lr_monitor:
  _target_: lightning.pytorch.callbacks.LearningRateMonitor
  logging_interval: step
# a BEV picture (map, GT, detections, predictions, plan) to wandb / <run>/media/ (inmp.lit.media)
media:
  _target_: inmp.lit.media.BevMediaCallback
  every_n_val_steps: 50
