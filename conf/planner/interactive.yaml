# f_I (eq. 13): expectation over p(tau_i | tau_0), the SDV reasons about others' reactions.
# Every key is an argument of inmp.model.planner.plan (schema: inmp.jobs.schema).
defaults:
  - _schema
  - _self_
mode: interactive
iters: 5             # LBP iterations (inmp.model.lbp)
damping: 0.5
chunk: null          # LBP runs of f_I batched at most this many at a time (null: all)
conditional: clamped # p(tau_i | tau_0): LBP with node 0 clamped (exact on a tree)
pairs: true
# beyond the paper: the probability pi that an actor reacts to the plan; the cost's expectation
# runs over pi p(tau_i | tau_0) + (1 - pi) p(tau_i) (1: the paper's f_I; 0: f_NI's cost).
# Main job C weights, learned perception, paired on the same seeds: pi 1 -> 0.5 SR 47.5 -> 70.0 %
# (n = 40, seeds 31000-31039, b 13 c 4, McNemar p 0.049); pooled over 140 episodes pi = 0.5 gives
# 65.7 %. Trained with 0.5 (main job D): 58.3 % of 120 (seeds 30000 / 31000 / 32000: 52.5 / 55.0 /
# 67.5 %), one training seed: no training effect resolved. planner.yield_prob=1 is the paper's f_I.
yield_prob: 0.5
# beyond the paper: lambda scales E_s(tau_0, tau_i) in the SDV's cost only (risk aversion;
# the marginals keep the learned E_s). 1: the paper's cost
safety_weight: 1.0
