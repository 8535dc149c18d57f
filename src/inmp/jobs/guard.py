"""What a job does when it fails, and what it must never destroy (issue 11).

- ``RunDirGuard``: a job started in a dir that holds a *completed* run first backs that run up
  into ``<run>/.inmp_guard/`` (``metrics.json``, ``csv/``, ``.hydra/``, ``.ddp/``, ``checkpoints/``;
  checkpoints as hard links, so this costs no disk). A failure puts the completed run back and
  writes its own record to ``<run>/failures/<utc>.json``; a success drops the backup. Hydra
  rewrites ``.hydra/`` before the job starts, so ``HydraBackup`` (a Hydra callback, see
  ``conf/hydra/default.yaml``) backs it up first.
- ``failure_info``: the error line and traceback every failure record carries.
"""

from __future__ import annotations

import logging
import os
import shutil
import traceback
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

from hydra.experimental.callback import Callback
from omegaconf import DictConfig

from inmp.jobs.record import RECORD_FILE, is_completed

log = logging.getLogger(__name__)

GUARD_DIR = ".inmp_guard"
FAILURES_DIR = "failures"
_PROTECTED = (RECORD_FILE, "csv", ".hydra", ".ddp", "checkpoints")
_KEEP_ON_RESTORE = ("crash.ckpt",)  # the failed job's own evidence stays beside the restored run


def is_completed_run(run_dir: Path) -> bool:
    """Does ``run_dir`` hold a completed training record?"""
    return is_completed(Path(run_dir) / RECORD_FILE)


def _copy(src: Path, dst: Path, link: bool) -> None:
    """Copy a file or tree. ``link``: hard-link the files where possible — only for files
    that every writer replaces atomically (checkpoints, see ``inmp.lit.guards``); a file
    rewritten in place (Hydra's ``.hydra/*.yaml``, the CSV log) would change its backup too."""

    def link_or_copy(s: str, d: str) -> None:
        try:
            if not link:
                raise OSError
            os.link(s, d)
        except OSError:
            shutil.copy2(s, d)

    if src.is_dir():
        shutil.copytree(src, dst, copy_function=link_or_copy)
    elif src.is_file():
        link_or_copy(str(src), str(dst))


def backup_entry(run_dir: Path, name: str) -> None:
    """Back ``run_dir/name`` up into the guard dir, unless a backup of it exists already (a
    backup left by an earlier, killed job is the last completed state: keep it)."""
    dst = run_dir / GUARD_DIR / name
    src = run_dir / name
    if dst.exists() or not src.exists():
        return
    dst.parent.mkdir(parents=True, exist_ok=True)
    _copy(src, dst, link=name == "checkpoints")


class RunDirGuard:
    """Keeps a completed run intact while a new job runs in its dir (see module doc)."""

    def __init__(self, run_dir: Path) -> None:
        self.run_dir = Path(run_dir)
        self.backup = self.run_dir / GUARD_DIR
        self.active = False

    def protect(self) -> bool:
        """Back the completed run up (if there is one); returns whether it did."""
        if is_completed_run(self.run_dir) or (self.backup / RECORD_FILE).is_file():
            for name in _PROTECTED:
                backup_entry(self.run_dir, name)
            self.active = True
            log.info(
                "%s holds a completed run: backed up to %s until this job succeeds",
                self.run_dir,
                self.backup,
            )
        return self.active

    def restore(self) -> None:
        """Put the completed run back (the failed job's ``crash.ckpt`` is kept)."""
        if not self.active:
            return
        for name in _PROTECTED:
            saved = self.backup / name
            if not saved.exists():
                continue
            target = self.run_dir / name
            keep = {n: target / n for n in _KEEP_ON_RESTORE if (target / n).is_file()}
            stash = {n: self.backup / f"keep-{n}" for n in keep}
            for n, p in keep.items():
                p.replace(stash[n])
            if target.is_dir():
                shutil.rmtree(target)
            elif target.exists():
                target.unlink()
            saved.replace(target)
            for n, p in stash.items():
                p.replace(target / n)
        shutil.rmtree(self.backup, ignore_errors=True)
        self.active = False

    def discard(self) -> None:
        """The new job succeeded: its files are the run now."""
        shutil.rmtree(self.backup, ignore_errors=True)
        self.active = False


def failure_info(exc: BaseException) -> dict[str, str]:
    """``{"error": "<Type>: <message>", "traceback": "..."}`` of an exception."""
    return {
        "error": f"{type(exc).__name__}: {exc}",
        "traceback": "".join(traceback.format_exception(type(exc), exc, exc.__traceback__)),
    }


def interrupt_signal(exc: BaseException) -> str | None:
    """Return "SIGTERM" / "SIGINT" when ``exc`` is how Lightning ends a run on that signal: its
    ``SIGTERMException`` (a ``SystemExit`` without a code: the process would exit 0, and a
    scheduler would count the preempted job as a success) or the ``SystemExit(1)`` it raises
    after a ``KeyboardInterrupt``; None for any other exception."""
    if type(exc).__name__ == "SIGTERMException":
        return "SIGTERM"
    if isinstance(exc, SystemExit) and isinstance(exc.__context__, KeyboardInterrupt):
        return "SIGINT"
    if isinstance(exc, KeyboardInterrupt):
        return "SIGINT"
    return None


def describe_interrupt(sig: str, step: int | None, run_dir: Path) -> str:
    """The error line of a run stopped by a signal: what stopped it and how to go on."""
    last = Path(run_dir) / "checkpoints" / "last.ckpt"
    at = f" at step {step}" if step is not None else ""
    how = "preempted or killed by the scheduler / kill" if sig == "SIGTERM" else "Ctrl-C"
    keep = (
        f"resume with ckpt_path=last ({last} holds the last validation)"
        if last.is_file()
        else "no checkpoint was written yet: rerun it"
    )
    return f"Interrupted: {sig}{at} ({how}); {keep}"


def failure_path(run_dir: Path) -> Path:
    """Where a failure beside a protected completed run is recorded."""
    stamp = datetime.now(timezone.utc).strftime("%Y-%m-%dT%H-%M-%S.%fZ")
    return Path(run_dir) / FAILURES_DIR / f"{stamp}.json"


class HydraBackup(Callback):
    """Hydra callback: back ``.hydra/`` of a completed run up before Hydra rewrites it for a
    new job in the same dir (``RunDirGuard`` then restores it if that job fails)."""

    def on_run_start(self, config: DictConfig, **kwargs: Any) -> None:
        self._backup(lambda: [Path(str(config.hydra.run.dir))])

    def on_multirun_start(self, config: DictConfig, **kwargs: Any) -> None:
        def job_dirs() -> list[Path]:
            sweep = Path(str(config.hydra.sweep.dir))
            return [d for d in sweep.iterdir() if d.is_dir()] if sweep.is_dir() else []

        self._backup(job_dirs)

    @staticmethod
    def _backup(dirs) -> None:
        try:
            found = dirs()
        except Exception:  # noqa: BLE001 -- an unresolvable dir is a fresh one: nothing to keep
            return
        for d in found:
            if is_completed_run(d):
                backup_entry(d, ".hydra")
