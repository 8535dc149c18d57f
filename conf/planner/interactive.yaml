# f_I (eq. 13): expectation over p(tau_i | tau_0), the SDV reasons about others' reactions.
mode: interactive
lbp_iters: 5
lbp_damping: 0.5
# beyond the paper: the probability pi that an actor reacts to the plan; the cost's expectation
# runs over pi p(tau_i | tau_0) + (1 - pi) p(tau_i) (1: the paper's f_I; 0: f_NI's cost)
yield_prob: 1.0
# beyond the paper: lambda scales E_s(tau_0, tau_i) in the SDV's cost only (risk aversion;
# the marginals keep the learned E_s). 1: the paper's cost
safety_weight: 1.0
