"""Faults injected into ``python -m inmp.train`` by the fault tests (``tests/test_faults.py``):
``+callbacks.fault={_target_: fault_inject.RaiseAt, step: N}`` with ``tests/`` on PYTHONPATH."""

from __future__ import annotations

import os
import signal

import lightning as L


class RaiseAt(L.Callback):
    """Raise ``RuntimeError("injected fault at step N")`` when training reaches step ``step``."""

    def __init__(self, step: int, kill: bool = False) -> None:
        self.step, self.kill = int(step), bool(kill)

    def on_train_batch_start(self, trainer: L.Trainer, *args) -> None:
        if trainer.global_step == self.step:
            if self.kill:  # like kill -9 from outside: no Python cleanup at all
                os.kill(os.getpid(), signal.SIGKILL)
            raise RuntimeError(f"injected fault at step {self.step}")
