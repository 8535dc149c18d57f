# f_NI (§4.3): expectation over the unconditioned p(tau_i) — NINMP.
mode: non_interactive
lbp_iters: 5
lbp_damping: 0.5
