# `python -m inmp.train -m ... hydra/launcher=slurm trainer=ddp2`: every sweep job is its own
# SLURM allocation of 1 node x 2 GPUs, one task per GPU. Lightning reads the ranks from SLURM
# (SLURMEnvironment) and starts no processes itself, so inmp.jobs.ddp's child launcher is idle;
# trainer.devices x trainer.num_nodes must equal tasks_per_node x nodes (Lightning checks).
# teacher.ckpt=auto needs the teacher trained first (inmp.jobs.teacher says how).
defaults:
  - submitit_slurm
  - _self_

nodes: 1
gpus_per_node: 2
tasks_per_node: 2
cpus_per_task: 8
mem_gb: 64
timeout_min: 240
partition: ${oc.env:SLURM_PARTITION,null}
submitit_folder: ${hydra.sweep.dir}/.submitit/%j
