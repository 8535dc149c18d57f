"""Single training runs in the tests skip the main job's final closed-loop evaluation."""

import os

os.environ.setdefault("INMP_FINAL_EVAL_EPISODES", "0")
