# Main entry point: `python -m inmp.train` (see README). Order as lightning-hydra-template:
# _self_ first, experiment last, so an experiment overrides everything it names.
defaults:
  - _self_
  - data: synthetic
  - model: cpu
  - loss: default
  - planner: interactive
  - trainer: cpu
  - logger: wandb
  - callbacks: default
  - paths: default
  - hydra: default
  - experiment: inmp_s
  - debug: null

task_name: train
# set by the experiment: teacher (INMP-T) | student (INMP-S variants) | baseline
stage: student
experiment_name: inmp_s
seed: 0
# "last" resumes this run dir's last checkpoint; a path resumes that checkpoint
ckpt_path: null
teacher:
  # auto: reuse (or train once, under a lock) the teacher for this data + model config
  # a path: that TeacherModule checkpoint; null: no teacher (no distillation)
  ckpt: auto
  seed: 0
optim:
  lr: 1.0e-3          # Adam; the paper's 1e-4 (§4.1) is for pretrained backbones: from scratch it barely moves L_P in 300 steps
  weight_decay: 0.0
  scheduler: cosine   # cosine | none
  warmup_steps: 20
# validation metric that picks the "best" checkpoint
monitor: val/mAP@1.0
tags: []
