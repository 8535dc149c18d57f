# No SDV prior stage: the run dir stands for the student's own weights (checkpoints/last.ckpt).
enabled: false
