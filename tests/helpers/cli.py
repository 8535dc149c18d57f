"""``python -m inmp.train`` as users run it, in a subprocess on the tiny configs."""

from __future__ import annotations

import subprocess
import sys

# the tiny data and model, in-process loading, 2 validation batches
TINY = [
    "data=synthetic_tiny",
    "model=tiny",
    "data.batch_size=2",
    "data.num_workers=0",
    "trainer.limit_val_batches=2",
    "trainer.log_every_n_steps=1",
]


def train(
    env: dict, *args: str, timeout: int = 600, prefix: list[str] | None = None, check: bool = True
) -> subprocess.CompletedProcess:
    """Run ``[prefix] python -m inmp.train args`` in ``env`` (``tests.helpers.env.clean_env``)
    from the parent of its output root; with ``check``, a non-zero exit raises with stderr."""
    cmd = (prefix or []) + [sys.executable, "-m", "inmp.train", *args]
    proc = subprocess.run(
        cmd,
        env=env,
        capture_output=True,
        text=True,
        timeout=timeout,
        cwd=env["INMP_OUTPUT_ROOT"].rsplit("/", 1)[0],
    )
    if check and proc.returncode != 0:
        raise AssertionError(f"{' '.join(args)} exited {proc.returncode}:\n{proc.stderr[-4000:]}")
    return proc
