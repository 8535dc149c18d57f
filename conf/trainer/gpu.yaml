defaults:
  - cpu
accelerator: gpu
devices: 1
precision: 16-mixed
max_steps: 20000
val_check_interval: 1000
