# Adam with linear warm-up + cosine decay to 5 % (inmp.lit.optim.OptimConfig; every key required).
defaults:
  - _schema
  - _self_
lr: 1.0e-3          # the paper's 1e-4 (§4.1) is for pretrained backbones: from scratch it barely moves L_P in 300 steps
weight_decay: 0.0
scheduler: cosine   # cosine | none
warmup_steps: 20
