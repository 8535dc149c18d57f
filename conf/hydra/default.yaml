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
