checkpoint:
  _target_: lightning.pytorch.callbacks.ModelCheckpoint
  dirpath: ${paths.output_dir}/checkpoints
  filename: "best-{step}"
  monitor: ${monitor}
  mode: ${monitor_mode}
  save_last: false     # last.ckpt is written by last_checkpoint, at every validation
  save_top_k: 1
  auto_insert_metric_name: false
lr_monitor:
  _target_: lightning.pytorch.callbacks.LearningRateMonitor
  logging_interval: step
# a BEV picture (map, GT, detections, predictions, plan) to wandb / <run>/media/ (inmp.lit.media)
media:
  _target_: inmp.lit.media.BevMediaCallback
  every_n_val_steps: 50
# checkpoints/last.ckpt at every validation, whatever the monitor does (inmp.lit.guards)
last_checkpoint:
  _target_: inmp.lit.guards.LastCheckpoint
  dirpath: ${paths.output_dir}/checkpoints
# stops at the first non-finite loss / gradient / weight; crash.ckpt keeps the last finite state
finite_guard:
  _target_: inmp.lit.guards.FiniteGuard
  dirpath: ${paths.output_dir}/checkpoints
# on resume, optim.lr of the config wins over the checkpoint's (e.g. after a NaN at a high lr)
config_lr:
  _target_: inmp.lit.guards.ConfigLearningRate
# a resumed run keeps its CSV history (trimmed to the checkpoint's step); flushed at validation
csv_history:
  _target_: inmp.lit.csv_history.CsvHistory
