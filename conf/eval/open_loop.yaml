# detection AP, prediction L2 / minMSD and planning L2 / collision rate on a held-out split
modes: [open_loop]
