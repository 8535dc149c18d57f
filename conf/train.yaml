# Main entry point: `python -m inmp.train` (see README). Order as lightning-hydra-template:
# _self_ first, experiment last, so an experiment overrides everything it names.
defaults:
  - _self_
  - data: synthetic
  - model: cpu
  - loss: default
  - optim: adam
  - planner: interactive
  - distill: teacher
  - sdv_prior: none   # dagger: the SDV energies fitted after the student (+~11 min; README)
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
  # a distilled student starts from the teacher's weights (inmp.model.transfer; beyond the
  # paper: AP @1 m 0.095 -> 0.267 at the same wall time, docs/results.md); false: from
  # scratch, as the paper. Experiments without a teacher (distill=no_teacher) set false
  init_student: true
# A single run ends with a closed-loop evaluation of its checkpoint on held-out seeds and the
# targets report (inmp.targets); 0 episodes skips it, sweeps (-m) always skip it. The tests set
# INMP_FINAL_EVAL_EPISODES=0 (tests/conftest.py).
final_eval:
  closed_loop_episodes: ${oc.decode:${oc.env:INMP_FINAL_EVAL_EPISODES,40}}
  seed_start: 30000
# validation metric that picks the "best" checkpoint
# (the planner's open-loop error: detection AP at 1 m stays ~0 for hundreds of CPU steps, and a
# monitor that never improves leaves best-*.ckpt at the first validation)
monitor: val/plan_L2@4.0s
monitor_mode: min   # min | max
tags: []
