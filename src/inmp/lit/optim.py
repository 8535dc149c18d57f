"""The ``optim`` config group (``conf/optim/*.yaml``): Adam with an optional warm-up + cosine."""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass

import torch

from inmp.core.fields import from_node

SCHEDULERS = ("cosine", "none")


@dataclass(frozen=True)
class OptimConfig:
    """Adam (paper §4.1: lr 1e-4, for pretrained backbones; from scratch 1e-3 is the default).

    scheduler: ``cosine`` (linear warm-up over warmup_steps, then cosine decay to 5 % of lr at
    trainer.max_steps) or ``none`` (constant lr).
    """

    lr: float
    weight_decay: float
    scheduler: str
    warmup_steps: int

    def __post_init__(self) -> None:
        if self.scheduler not in SCHEDULERS:
            raise ValueError(f"optim.scheduler={self.scheduler!r}: one of {SCHEDULERS}")
        if not self.lr > 0 or self.weight_decay < 0 or self.warmup_steps < 0:
            raise ValueError(
                f"optim: lr={self.lr} must be > 0, weight_decay={self.weight_decay} and "
                f"warmup_steps={self.warmup_steps} >= 0"
            )

    @classmethod
    def of(cls, node: Mapping) -> OptimConfig:
        """From the group's node (every field, nothing else: a ValueError names the others)."""
        return from_node(cls, node, "optim", "conf/optim/adam.yaml")


def make_optimizer(
    cfg: Mapping, params: Iterable[torch.nn.Parameter]
) -> dict | torch.optim.Optimizer:
    """Adam over ``params`` from a job config's ``optim`` group, its schedule stepped once per
    optimiser step up to ``trainer.max_steps``."""
    optim = OptimConfig.of(cfg["optim"])
    opt = torch.optim.Adam(params, lr=optim.lr, weight_decay=optim.weight_decay)
    total = int(cfg["trainer"].get("max_steps") or 0)
    warm = optim.warmup_steps
    if optim.scheduler == "none" or total <= 0:
        return opt

    def factor(step: int) -> float:
        if step < warm:
            return (step + 1) / max(warm, 1)
        t = min(1.0, (step - warm) / max(total - warm, 1))
        return 0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * t))

    sched = torch.optim.lr_scheduler.LambdaLR(opt, factor)
    return {"optimizer": opt, "lr_scheduler": {"scheduler": sched, "interval": "step"}}
