# @package _global_
# eval=paired: closed loop only, the checkpoint in both planner modes (f_I vs f_NI; ckpt=expert:
# expert vs expert_ni) on identical seeds, paired -> eval_paired.json (eval_gt_paired.json with
# perception=gt). The same as eval=closed_loop closed_loop.compare_modes=true.
eval:
  modes: [closed_loop]
closed_loop:
  compare_modes: true
