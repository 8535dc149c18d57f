# @package _global_
# Table 4 variant (d): L_DP + L_DF
loss:
  do: false
  dp: true
  df: true
