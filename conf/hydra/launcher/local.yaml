# `hydra/launcher=local`: the submitit pipeline of hydra/launcher=slurm on this machine (each
# sweep job a local subprocess, one task, no GPUs requested), to try a sweep before a cluster.
defaults:
  - submitit_local
  - _self_

nodes: 1
tasks_per_node: 1
gpus_per_node: 0
timeout_min: 60
submitit_folder: ${hydra.sweep.dir}/.submitit/%j
