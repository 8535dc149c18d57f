# @package _global_
# Distillation from a frozen INMP-T (L_DO, L_DP, L_DF of §3.4): the teacher is reused or trained
# once (teacher.ckpt=auto, or a path), and its forward needs optical flow in training.
loss:
  do: true
  dp: true
  df: true
teacher:
  ckpt: auto
data:
  flow: true
