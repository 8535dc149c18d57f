# 2 devices per job, correct inside `-m` multiruns (inmp.jobs.ddp). Use
# trainer.accelerator=cpu to run it with gloo on a CPU machine.
defaults:
  - cpu
accelerator: auto
devices: 2
strategy: ddp
sync_batchnorm: true
