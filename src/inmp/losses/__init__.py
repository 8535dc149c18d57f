"""Training losses of the paper (§3.2-3.5): detection, planning and distillation terms."""
