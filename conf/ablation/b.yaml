# @package _global_
# Table 4 variant (b): L_DO + L_DP
loss:
  do: true
  dp: true
  df: false
