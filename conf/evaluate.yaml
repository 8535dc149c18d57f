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
# a .ckpt file | a run dir (its final last.ckpt, else its best-*.ckpt) | a sweep dir (every job in it)
# | expert (the privileged ExpertDriver) | expert_ni (the same, interactive=False: treats every
# car as non-cooperative) | lane_keep (the lane keeper); the references are closed-loop only
ckpt: ???
device: cpu                 # cpu | cuda
# learned: the network plans against its own detections (the benchmark) | gt: against the GT
# agents' present state (boxes, classes, past tracks; every future stays hidden) | tracked: its
# detections through a BEV tracker over replans (inmp.closed_loop.tracking). Closed loop;
# open loop only records it (its validation already logs the GT-actor planner's metrics).
perception: learned
# null: the checkpoint's own planner (planner.mode of its training) | interactive (f_I) |
# non_interactive (f_NI), set after loading; INMP checkpoints only (not the baselines)
planner_mode: null
# inference knobs of a trained INMP net, nothing retrained (open and closed loop), e.g.
# inference.yield_prob=0.5 inference.score_thresh=0.3. null: the checkpoint's own. Results get
# a suffix per knob set, e.g. eval_yield_prob0.5.json
inference:
  yield_prob: null     # f_I hedged with f_NI's marginals: pi of inmp.model.planner (1: f_I)
  score_thresh: null   # the detection score an actor needs to enter the planner
  goal_weight: null    # the fixed eval-mode w_g of E_g
  safety_weight: null  # lambda of inmp.model.planner: E_s in the SDV's cost (1: the paper's)
  drivable_weight: null  # w_r of E_r (inmp.model.drivable), the SDV's off-road energy (0: the paper's cost)
  drivable_margin: null  # h (m) of E_r: the road must also go on h to either side of each waypoint (0: the waypoint only)
  drivable_lane_width: null  # W (m) of E_r: beyond the raster, off road = the centre or a side farther than W / 2 from every lane of the route (0: not judged)
  d_safe: null         # E_s's margin for the SDV in eval mode (model.safety.eval_d_safe)
  d_lon: null          # E_s's margin along the SDV's heading in eval mode (model.safety.eval_d_lon)
  d_actors: null       # E_s's margin between actors in eval mode (model.safety.eval_d_actors)
  dead_end_length: null  # L (m) of E_g's dead-end cost on a route of lanes (model.goal.dead_end_length)
  dead_end_cost: null  # c (m) of E_g's dead-end cost (model.goal.dead_end_cost; 0: none, the paper's E_g)
  progress_weight: null  # w_p (per m) of E_g's eval-mode progress reward (model.goal.eval_progress_weight; 0: none)
  plan_mbr: null       # T of tau_0*'s minimum-Bayes-risk decoding (model.eval_plan_mbr; 0: argmin)
  prediction_mbr: null  # T of the predictions' minimum-Bayes-risk decoding (model.eval_prediction_mbr; 0: argmax)
  keep_speed_prob: null  # the actors' sampler keep_speed_prob in eval mode (model.sampler.eval_keep_speed_prob)
# written in the checkpoint's run dir (references: Hydra's output dir). null: eval<suffix>.json,
# suffix _gt / _interactive / _non_interactive / _paired for each non-default mode (e.g.
# eval_gt_paired.json), so modes never overwrite each other; eval.json is the default mode
# (what inmp.report.results reads). Videos get the same suffix: episode_<seed><suffix>.mp4.
output_name: null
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
  # the route the planner gets: null = as in the checkpoint's training worlds (route_lanes:
  # true in all of them -> every lane the route allows, else the fixed lane change); true |
  # false for every scenario (a scenario's own route_lanes wins)
  route_lanes: null
  duration_s: null          # overrides every scenario's time limit (s)
  max_steps: null           # optional cap on simulation steps per episode (a timeout when hit)
  # seconds the privileged expert drives first while the policy only watches (every driver
  # alike): 0 = the policy drives from the start, its past padded by repeating the first frame;
  # 2 = it takes over with a full 2-s window (a past that training windows show)
  warmup_s: 0.0
  workers: 2                # spawn processes; each loads the checkpoint once
  replan_hz: 2.0            # planning rate; the tracker drives at the simulation rate (10 Hz)
  # INMP networks lift only each planning step's new frame and reuse the episode's earlier
  # lifted maps (inmp.model.streaming: the same F_b as the full recompute, ~5x less encoder
  # work); false re-encodes all past frames every step. Baselines always run in full.
  streaming: true
  weathers: null            # null: the checkpoint's data.synthetic.weathers, drawn per episode
  video_seed: null          # this episode is also written as episode_<seed>.mp4 beside eval.json
  tracker: {}               # inmp.closed_loop.control.TrackerConfig fields
  # true (with eval=closed_loop): drive the checkpoint in both planner modes, interactive (A)
  # and non_interactive (B), on identical seeds (ckpt=expert: expert vs expert_ni) and pair
  # them: per-arm metrics, per-episode success, discordant counts b (only A succeeded) / c
  # (only B), McNemar's exact p and a paired bootstrap interval of SR_A - SR_B
  compare_modes: false
  paired: {n_boot: 10000, seed: 0, level: 0.95}   # the bootstrap: resamples, its seed, level
