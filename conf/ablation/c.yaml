# @package _global_
# Table 4 variant (c): L_DO + L_DF
loss:
  do: true
  dp: false
  df: true
