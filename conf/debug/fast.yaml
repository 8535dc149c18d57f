# @package _global_
# A few steps end to end, to check a config before a long run.
trainer:
  max_steps: 4
  val_check_interval: 2
  limit_val_batches: 2
logger: {}
