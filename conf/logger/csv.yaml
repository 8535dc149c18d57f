csv:
  _target_: inmp.lit.csv_history.ResumableCSVLogger  # keeps metrics.csv across a resume
  save_dir: ${paths.output_dir}
  name: csv
  version: ""
