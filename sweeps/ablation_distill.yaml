# Table 4: INMP-S with the distillation terms switched on and off, over seeds.
#   python -m inmp.train -m --config-dir sweeps --config-name ablation_distill
# then: python -m inmp.evaluate -m ckpt=<sweep dir> eval=closed_loop ; notebooks/tables.ipynb
defaults:
  - train
  - _self_

task_name: ablation_distill
experiment_name: inmp_s

hydra:
  sweeper:
    params:
      +ablation: a,b,c,d,e
      seed: 0,1,2
