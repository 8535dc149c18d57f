# After a single run's student: the SDV's cheap energies (E_m + E_h) fitted on the expert's train
# windows and one DAgger iteration of the student's own closed loop, attached as
# checkpoints/sdv_prior.ckpt (inmp.jobs.sdv_prior; docs/results.md, "One DAgger iteration of the
# student itself"). Single runs only: sweeps (-m) and the tests skip it, as the final evaluation.
enabled: ${oc.decode:${oc.env:INMP_SDV_PRIOR,true}}
scale: 2.0            # lambda: the fitted energies' weight in the SDV's unary
collect:
  batch_size: 8
  num_workers: 2
  val: false          # true: also the val windows, for the fit's own plan L2 in sdv_prior.json (~40 s)
rollout:
  episodes: 40
  seed_start: 54100   # held out of every data split and of final_eval's seeds
  vehicles: [32]      # the dense merge, where the student's own states differ most from the expert's
  duration_s: null    # null: the merge world's own (20 s)
  replan_hz: 2.0
  label_hz: 1.0       # a labelled window every second plan (the expert's 4-s copy is its cost)
  workers: 2
fit:
  hidden: 128
  history: true
  stream: true
  gaps: true
  actors: det
  follow_route: true
  steps: 6000        # 3000 x 4 draws (main job AE): plan 3.38 m, SR 83.3 % vs 3.18 m, 90.0 % (docs/results.md)
  batch: 256
  lr: 1.0e-3
  T: 0.5
  draws: 8           # candidate sets per train window
  seed: 0
  log_every: 1000
