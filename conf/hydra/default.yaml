run:
  dir: ${paths.output_root}/${task_name}/runs/${now:%Y-%m-%d_%H-%M-%S}_${experiment_name}
sweep:
  dir: ${paths.output_root}/${task_name}/multiruns/${now:%Y-%m-%d_%H-%M-%S}
  subdir: ${hydra.job.num}
job:
  chdir: false
job_logging:
  root:
    level: INFO
# a rerun into a completed run dir must not lose its .hydra/ if it fails (inmp.jobs.guard)
callbacks:
  keep_completed_run:
    _target_: inmp.jobs.guard.HydraBackup
