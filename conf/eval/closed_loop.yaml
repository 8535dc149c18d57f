# SR, RL and inference time over closed-loop episodes in the reactive world (paper §4.3)
modes: [closed_loop]
