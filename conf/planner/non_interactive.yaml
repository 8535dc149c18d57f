# f_NI (§4.3): expectation over the unconditioned p(tau_i) — NINMP.
# Every key is an argument of inmp.model.planner.plan (schema: inmp.jobs.schema).
defaults:
  - _schema
  - _self_
mode: non_interactive
iters: 5             # LBP iterations (inmp.model.lbp)
damping: 0.5
chunk: null          # LBP runs of f_I batched at most this many at a time (null: all)
conditional: clamped # p(tau_i | tau_0): LBP with node 0 clamped (exact on a tree)
pairs: true
# beyond the paper: lambda scales E_s(tau_0, tau_i) in the SDV's cost only (risk aversion;
# the marginals keep the learned E_s). 1: the paper's cost
safety_weight: 1.0
# pi of the hedged f_I (interactive only)
yield_prob: 1.0
