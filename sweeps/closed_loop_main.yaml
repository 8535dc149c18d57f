# Table 3 (and Tables 1-2 on the same runs): NINMP-S, INMP-S-ND, INMP-S, INMP-T, over seeds.
#   python -m inmp.train -m --config-dir sweeps --config-name closed_loop_main
# then: python -m inmp.evaluate -m ckpt=<sweep dir> eval=all ; notebooks/tables.ipynb
defaults:
  - train
  - _self_

task_name: closed_loop_main

hydra:
  sweeper:
    params:
      experiment: ninmp_s,inmp_s_nd,inmp_s,inmp_t
      seed: 0,1,2
