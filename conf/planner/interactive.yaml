# f_I (eq. 13): expectation over p(tau_i | tau_0), the SDV reasons about others' reactions.
mode: interactive
lbp_iters: 5
lbp_damping: 0.5
