# @package _global_
# No distillation: no teacher, no distillation terms (INMP-T itself, INMP-S-ND, the baselines).
# Flow stays as the experiment sets it (the teacher needs it for its own flow branch).
loss:
  do: false
  dp: false
  df: false
teacher:
  ckpt: null
  init_student: false
