# @package _global_
# Table 4 variant (a): INMP-S without distillation (no L_DO, L_DP, L_DF)
loss:
  do: false
  dp: false
  df: false
teacher:
  ckpt: null
  init_student: false
data:
  flow: false
experiment_name: inmp_s_nd
