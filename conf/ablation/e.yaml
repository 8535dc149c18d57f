# @package _global_
# Table 4 variant (e): L_DO + L_DP + L_DF (the paper's INMP-S)
loss:
  do: true
  dp: true
  df: true
