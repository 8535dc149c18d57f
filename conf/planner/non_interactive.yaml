# f_NI (§4.3): expectation over the unconditioned p(tau_i) — NINMP.
mode: non_interactive
lbp_iters: 5
lbp_damping: 0.5
# beyond the paper: lambda scales E_s(tau_0, tau_i) in the SDV's cost only (risk aversion;
# the marginals keep the learned E_s). 1: the paper's cost
safety_weight: 1.0
