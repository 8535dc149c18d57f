"""The INMP network (paper §3.1-3.3): BEV encoder, detection head, sampler, energies, planner."""
