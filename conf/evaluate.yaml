# `python -m inmp.evaluate ckpt=PATH eval=open_loop|closed_loop|all` (inmp.evaluate).
# Also as a multirun over checkpoints: `python -m inmp.evaluate -m ckpt=a.ckpt,b.ckpt`.
defaults:
  - hydra: default
  - _self_
  - eval: all
  - paths: default

# hydra/default's sweep dir goes through paths.root_dir = ${hydra:runtime.cwd}, which cannot
# be resolved before a multirun's jobs start (oc.env resolves its default eagerly): the same
# place, relative to the working dir, without it.
hydra:
  sweep:
    dir: ${oc.env:INMP_OUTPUT_ROOT,outputs}/${task_name}/multiruns/${now:%Y-%m-%d_%H-%M-%S}

task_name: evaluate
experiment_name: eval
# a .ckpt file | a run dir (its best checkpoint, else last.ckpt) | a sweep dir (every job in it)
# | expert (the privileged ExpertDriver) | lane_keep (the lane keeper), closed-loop only
ckpt: ???
device: cpu                 # cpu | cuda
output_name: eval.json      # written in the checkpoint's run dir (expert / lane_keep: Hydra's output dir)
# auto: also log to wandb (metrics, episode table, the video_seed episode's video) when the
# checkpoint's training run used logger=wandb | on | off
wandb: auto

open_loop:
  split: val                # val | test split of the checkpoint's own data config
  batch_size: 4
  num_workers: 0
  limit_batches: null       # at most this many batches; null: the whole split
  cache_dir: null           # episode store root; null: the checkpoint's data.cache_dir

closed_loop:
  episodes: 40
  seed_start: 30000         # seeds seed_start .. seed_start + episodes - 1, held out of every split
  scenarios:                # inmp.world.sim.WorldConfig kwargs, cycled over the episodes
    - {scenario: merge}     # the paper's showcase: merge from the ramp into dense traffic
  duration_s: null          # overrides every scenario's time limit (s)
  max_steps: null           # optional cap on simulation steps per episode (a timeout when hit)
  workers: 2                # spawn processes; each loads the checkpoint once
  replan_hz: 2.0            # planning rate; the tracker drives at the simulation rate (10 Hz)
  weathers: null            # null: the checkpoint's data.synthetic.weathers, drawn per episode
  video_seed: null          # this episode is also written as episode_<seed>.mp4 beside eval.json
  tracker: {}               # inmp.closed_loop.control.TrackerConfig fields
