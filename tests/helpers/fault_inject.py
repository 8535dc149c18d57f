"""Faults injected into ``python -m inmp.train`` by the fault tests (``tests/test_faults.py``,
``tests/test_resume.py``): ``+callbacks.fault={_target_: tests.helpers.fault_inject.RaiseAt,
step: N}`` with the repository on PYTHONPATH (``tests.helpers.env.pythonpath``)."""

from __future__ import annotations

import os
import signal

import lightning as L


class RaiseAt(L.Callback):
    """Raise ``RuntimeError("injected fault at step N")`` when training reaches step ``step``."""

    def __init__(self, step: int, kill: bool = False, signal: str = "") -> None:
        # kill: like kill -9 from outside (no Python cleanup at all); signal: send that one
        # (SIGTERM: a scheduler's preemption, SIGINT: Ctrl-C)
        self.step, self.signal = int(step), "SIGKILL" if kill else signal

    def on_train_batch_start(self, trainer: L.Trainer, *args) -> None:
        if trainer.global_step == self.step:
            if self.signal:
                if self.signal == "SIGINT" and signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
                    # a job started in the background by a non-interactive shell (as CI may
                    # start it) inherits SIGINT ignored; a Ctrl-C in a terminal is not
                    signal.signal(signal.SIGINT, signal.default_int_handler)
                os.kill(os.getpid(), getattr(signal, self.signal))
                return
            raise RuntimeError(f"injected fault at step {self.step}")
