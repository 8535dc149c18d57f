"""Callbacks that make a run's checkpoints trustworthy (issue 11).

- ``LastCheckpoint``: ``checkpoints/last.ckpt`` at every validation of ``fit``, whatever the
  monitor does (Lightning 2.6 refreshes ``last.ckpt`` only when a top-k checkpoint is saved,
  so a monitor that stops improving leaves it at an old step). Lightning writes a local
  checkpoint to a temporary file and renames it (fsspec transaction): a ``kill -9`` during the
  write leaves the previous file, and ``inmp.jobs.guard`` may hard-link checkpoints.
- ``FiniteGuard``: keeps the training state (weights, buffers, optimiser) of the last two step
  starts. When a step goes non-finite (loss, gradients, or weights / buffers after it) it
  puts back the state from before the update that preceded the failure — whose loss, gradients
  and update were all finite — writes it to ``checkpoints/crash.ckpt`` and rewrites the error
  to say exactly that. Batch-norm buffers are part of the state: the failing forward has
  already pushed NaN into the running statistics before any loss check can fire.
"""

from __future__ import annotations

import copy
from collections import deque
from pathlib import Path
from typing import Any

import lightning as L
import torch
from lightning.pytorch.callbacks import Checkpoint

CRASH_FLAG = "inmp_crash_handled"  # set on an exception whose crash.ckpt FiniteGuard decided


class LastCheckpoint(Checkpoint):
    """``<dirpath>/last.ckpt`` after every validation during fit (a ``Checkpoint`` so Lightning
    runs it after ``ModelCheckpoint``, whose updated state then goes into the file)."""

    def __init__(self, dirpath: str) -> None:
        self.dirpath = Path(dirpath)

    def on_validation_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        if trainer.sanity_checking or trainer.state.fn != "fit":
            return
        trainer.save_checkpoint(self.dirpath / "last.ckpt")


def _clone(obj: Any) -> Any:
    """A detached deep copy of a (nested) state dict."""
    if isinstance(obj, torch.Tensor):
        return obj.detach().clone()
    if isinstance(obj, dict):
        return {k: _clone(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return type(obj)(_clone(v) for v in obj)
    return copy.deepcopy(obj)


def non_finite_tensors(named: dict[str, torch.Tensor]) -> list[str]:
    """Names of the floating tensors in ``named`` holding NaN or inf."""
    return [
        k
        for k, v in named.items()
        if torch.is_floating_point(v) and not bool(torch.isfinite(v).all())
    ]


class FiniteGuard(L.Callback):
    """Stops at the first non-finite step and leaves the last finite state in crash.ckpt."""

    def __init__(self, dirpath: str) -> None:
        self.dirpath = Path(dirpath)
        self._starts: deque[tuple[int, dict, list]] = deque(maxlen=2)  # (step, module, optims)
        self._failed_step: int | None = None

    def on_train_batch_start(
        self, trainer: L.Trainer, pl_module: L.LightningModule, batch: Any, batch_idx: int
    ) -> None:
        self._starts.append(
            (
                trainer.global_step,
                _clone(pl_module.state_dict()),
                [_clone(o.state_dict()) for o in trainer.optimizers],
            )
        )

    def on_before_optimizer_step(
        self, trainer: L.Trainer, pl_module: L.LightningModule, optimizer: torch.optim.Optimizer
    ) -> None:
        grads = {n: p.grad for n, p in pl_module.named_parameters() if p.grad is not None}
        bad = non_finite_tensors(grads)
        if bad:
            raise FloatingPointError(
                f"non-finite gradients at step {trainer.global_step} in "
                f"{len(bad)} tensors (first: {', '.join(bad[:5])})"
            )

    def on_train_batch_end(
        self,
        trainer: L.Trainer,
        pl_module: L.LightningModule,
        outputs: Any,
        batch: Any,
        batch_idx: int,
    ) -> None:
        # buffers too: a batch-norm running variance can overflow while the loss stays finite
        bad = non_finite_tensors(pl_module.state_dict())
        if bad:
            raise FloatingPointError(
                f"non-finite weights or buffers after step "
                f"{trainer.global_step - 1} in {len(bad)} tensors (first: "
                f"{', '.join(bad[:5])})"
            )

    def on_exception(
        self, trainer: L.Trainer, pl_module: L.LightningModule, exception: BaseException
    ) -> None:
        if not isinstance(exception, FloatingPointError) or not self._starts:
            return
        step, module_state, optim_states = self._starts[0]  # before the last update
        pl_module.load_state_dict(module_state)
        for opt, state in zip(trainer.optimizers, optim_states):
            opt.load_state_dict(state)
        setattr(exception, CRASH_FLAG, True)
        still_bad = non_finite_tensors(pl_module.state_dict())
        if still_bad:  # e.g. NaN in the initial weights or a NaN input: nothing finite to keep
            exception.args = (
                f"{exception.args[0] if exception.args else exception}; the state "
                f"before it is non-finite too ({', '.join(still_bad[:5])}): no "
                "crash.ckpt written",
            )
            return
        crash = self.dirpath / "crash.ckpt"
        trainer.save_checkpoint(crash)
        last = self.dirpath / "last.ckpt"
        kept = (
            f"checkpoints/last.ckpt is from step {_step_of(last)}"
            if last.is_file()
            else "there is no checkpoints/last.ckpt yet (no validation ran)"
        )
        # The message of inmp.lit.modules.check_finite claims a last.ckpt that may not exist:
        # replace its claims with what is on disk now.
        head = str(exception).split(". The weights were not updated", 1)[0]
        exception.args = (
            f"{head}. {crash} holds the state from the start of step {step} (all weights, "
            f"buffers and optimiser moments finite; the counter in it says step "
            f"{trainer.global_step}); {kept}. Lower optim.lr (or check the data: "
            f"Sample.validate) and resume with ckpt_path={crash}",
        )


def _step_of(path: Path) -> int | str:
    try:
        return int(torch.load(path, map_location="cpu", weights_only=False)["global_step"])
    except Exception:  # noqa: BLE001 -- only a message detail
        return "?"


class ConfigLearningRate(L.Callback):
    """On resume, ``optim.lr`` of this run's config wins over the one saved in the checkpoint
    (Lightning restores the optimiser's and the scheduler's learning rates with their state:
    resuming a run that diverged at lr 1e6 with ``optim.lr=1e-3`` would go on at 1e6)."""

    def on_train_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        lr = float(pl_module.cfg["optim"]["lr"])
        scheds = [c.scheduler for c in trainer.lr_scheduler_configs]
        for opt in trainer.optimizers:
            for group in opt.param_groups:
                group["initial_lr"] = lr
        for sched in scheds:
            if not hasattr(sched, "lr_lambdas"):  # only LambdaLR is built here (make_optimizer)
                continue
            sched.base_lrs = [lr] * len(sched.base_lrs)
            new = [lr * f(sched.last_epoch) for f in sched.lr_lambdas]
            for group, value in zip(sched.optimizer.param_groups, new):
                group["lr"] = value
            sched._last_lr = new
        if not scheds:
            for opt in trainer.optimizers:
                for group in opt.param_groups:
                    group["lr"] = lr
