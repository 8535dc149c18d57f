# open-loop metrics on the checkpoint's val/test split, then the closed-loop benchmark
modes: [open_loop, closed_loop]
