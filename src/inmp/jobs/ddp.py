"""DDP that stays correct inside a Hydra multirun.

Upstream Lightning (#11300; fix #11617 reverted in #15737) re-launches ranks > 0 with the
*original* ``sys.argv``: inside ``-m`` every child runs its own sweep into a second sweep dir,
only the first job gets a fresh process group, and env vars left behind by job 1
(``LOCAL_RANK`` ...) make job 2 believe its ranks were created externally, so ``devices=1,2``
silently reports world size 2 with one process.

The fix here: every rank > 0 of a job re-runs *that job's own resolved config* (saved in the
job dir) through ``python -m inmp.train`` with ``INMP_DDP_CHILD_CONFIG`` pointing at it —
no argv, no Hydra sweep. After each job the rank-0 process waits for its children, destroys
the process group and removes the rendezvous env vars, so the next job starts clean with a
fresh port.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import torch.distributed as dist
from lightning.pytorch.strategies import DDPStrategy
from lightning.pytorch.strategies.launchers.subprocess_script import _SubprocessScriptLauncher

CHILD_ENV = "INMP_DDP_CHILD_CONFIG"
_RENDEZVOUS_VARS = ("MASTER_ADDR", "MASTER_PORT", "NODE_RANK", "LOCAL_RANK", "WORLD_SIZE")


class _JobConfigLauncher(_SubprocessScriptLauncher):
    """Starts ranks 1..n-1 as ``python -m inmp.train`` on the job's saved config."""

    def __init__(self, *args, child_config: Path, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.child_config = Path(child_config)

    def _call_children_scripts(self) -> None:
        self._check_can_spawn_children()
        env = self.cluster_environment
        os.environ["MASTER_ADDR"] = env.main_address
        os.environ["MASTER_PORT"] = str(env.main_port)
        os.environ["NODE_RANK"] = str(env.node_rank())
        os.environ["LOCAL_RANK"] = str(env.local_rank())
        os.environ["WORLD_SIZE"] = str(self.num_processes * self.num_nodes)
        for local_rank in range(1, self.num_processes):
            child_env = os.environ.copy()
            child_env["LOCAL_RANK"] = str(local_rank)
            child_env[CHILD_ENV] = str(self.child_config)
            cmd = [sys.executable, "-m", "inmp.train"]
            self.procs.append(subprocess.Popen(cmd, env=child_env, cwd=os.getcwd()))


class JobScopedDDPStrategy(DDPStrategy):
    """``strategy=ddp`` whose child ranks run the current job's config (see module doc)."""

    def __init__(self, child_config: str | Path, **kwargs) -> None:
        super().__init__(**kwargs)
        self.child_config = Path(child_config)

    def _configure_launcher(self) -> None:
        if self._start_method == "popen":
            self._launcher = _JobConfigLauncher(
                self.cluster_environment,
                self.num_processes,
                self.num_nodes,
                child_config=self.child_config,
            )
        else:
            super()._configure_launcher()


def is_ddp_child() -> bool:
    """Is this process a DDP rank > 0 started by ``JobScopedDDPStrategy``?"""
    return CHILD_ENV in os.environ


def finish_job(strategy: object | None, timeout_s: float = 300.0) -> None:
    """Rank 0 after a job: reap child ranks, drop the process group and the rendezvous vars."""
    launcher = getattr(strategy, "launcher", None)
    for proc in getattr(launcher, "procs", []) or []:
        try:
            proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
    if dist.is_available() and dist.is_initialized():
        dist.destroy_process_group()
    if not is_ddp_child():
        for var in _RENDEZVOUS_VARS:
            os.environ.pop(var, None)
