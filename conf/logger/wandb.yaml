# wandb runs offline under the job dir when no API key is set (`wandb sync` later).
csv:
  _target_: inmp.lit.csv_history.ResumableCSVLogger  # keeps metrics.csv across a resume
  save_dir: ${paths.output_dir}
  name: csv
  version: ""
wandb:
  _target_: lightning.pytorch.loggers.WandbLogger
  project: inmp
  save_dir: ${paths.output_dir}
  group: null      # filled with the sweep name at run time
  job_type: ${experiment_name}
  tags: ${tags}
  log_model: false
