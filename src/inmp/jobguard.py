"""What a job does when it fails, and what it must never destroy (issue 11).

- ``RunDirGuard``: a job started in a dir that holds a *completed* run first backs that run up
  into ``<run>/.inmp_guard/`` (``metrics.json``, ``csv/``, ``.hydra/``, ``.ddp/``, ``checkpoints/``;
  checkpoints as hard links, so this costs no disk). A failure puts the completed run back and
  writes its own record to ``<run>/failures/<utc>.json``; a success drops the backup. Hydra
  rewrites ``.hydra/`` before the job starts, so ``HydraBackup`` (a Hydra callback, see
  ``conf/hydra/default.yaml``) backs it up first.
- ``failure_info``: the error line and traceback every failure record carries.
- ``check_config_values``: numbers given as text (``trainer.max_steps=abc``) are rejected
  naming the key, before Lightning fails on them with a bare ``TypeError``.
- ``check_resume``: resuming a checkpoint with a config that changes what is being trained
  (model, data, loss, planner, seed, stage) is refused, naming every key that differs.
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
from omegaconf import DictConfig, OmegaConf

from inmp.record import RECORD_FILE, is_completed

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
    """ "SIGTERM" / "SIGINT" when ``exc`` is how Lightning ends a run on that signal: its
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


# --- config value checks --------------------------------------------------------------------

# keys Lightning / the data module read as numbers; given as text they fail deep inside with a
# TypeError that names no key
_INT_KEYS = (
    "seed",
    "trainer.max_steps",
    "trainer.max_epochs",
    "trainer.min_steps",
    "trainer.log_every_n_steps",
    "trainer.accumulate_grad_batches",
    "trainer.num_nodes",
    "trainer.check_val_every_n_epoch",
    "data.batch_size",
    "data.num_workers",
    "optim.warmup_steps",
)
_NUMBER_KEYS = (
    "trainer.val_check_interval",
    "trainer.limit_train_batches",
    "trainer.limit_val_batches",
    "trainer.gradient_clip_val",
    "optim.lr",
    "optim.weight_decay",
)


def check_config_values(cfg: DictConfig, error: type[Exception] = ValueError) -> None:
    """Raise ``error`` naming the first key whose value is not a number where one is needed."""
    for key in _INT_KEYS + _NUMBER_KEYS:
        value = OmegaConf.select(cfg, key, default=None)
        if value is None:
            continue
        ok = isinstance(value, int) if key in _INT_KEYS else isinstance(value, (int, float))
        if not ok or isinstance(value, bool):
            kind = "an integer" if key in _INT_KEYS else "a number"
            raise error(
                f"{key}={value!r} must be {kind} (e.g. {key}="
                f"{OmegaConf.select(_EXAMPLES, key, default=1)})"
            )


_EXAMPLES = OmegaConf.create(
    {
        "trainer": {"max_steps": 700, "val_check_interval": 50},
        "optim": {"lr": 1.0e-3},
        "data": {"batch_size": 4},
    }
)


# --- resuming a checkpoint with a changed config ------------------------------------------

# what is being trained: changing one of these under an existing checkpoint is a different run
_IDENTITY_KEYS = ("stage", "experiment_name", "seed", "model", "planner", "loss", "data")
# data keys that change how batches are served or where they are read, not what is learned
# (as inmp.lit.teacher and inmp.report.results treat them)
_SERVING_KEYS = (
    "data.batch_size",
    "data.num_workers",
    "data.cache_dir",
    "data.pin_memory",
    "data.persistent_workers",
    "data.synthetic.gen_workers",
    "data.synthetic.cache_size",
    "data.nuscenes.dataroot",
)


def flatten(d: Any, prefix: str = "") -> dict[str, Any]:
    """``{"a": {"b": 1}}`` -> ``{"a.b": 1}`` (lists stay values)."""
    if not isinstance(d, dict):
        return {prefix: d}
    out: dict[str, Any] = {}
    for k, v in d.items():
        out.update(flatten(v, f"{prefix}.{k}" if prefix else str(k)))
    return out


def config_diff(old: dict, new: dict) -> dict[str, tuple[Any, Any]]:
    """Every dotted key whose value differs: ``{key: (old, new)}``; missing -> ``"<unset>"``."""
    fo, fn = flatten(old), flatten(new)
    return {
        k: (fo.get(k, "<unset>"), fn.get(k, "<unset>"))
        for k in sorted(set(fo) | set(fn))
        if fo.get(k, "<unset>") != fn.get(k, "<unset>")
    }


def _is_identity(key: str) -> bool:
    if any(key == s or key.startswith(s + ".") for s in _SERVING_KEYS):
        return False
    return any(key == p or key.startswith(p + ".") for p in _IDENTITY_KEYS)


def check_resume(ckpt_path: str | Path, cfg: dict, error: type[Exception] = ValueError) -> dict:
    """Refuse to resume ``ckpt_path`` with a config that trains something else, naming every
    differing key; returns the other changed keys (optimiser, trainer, ...), which are allowed
    (e.g. a lower ``optim.lr`` after a NaN) and get logged."""
    import torch

    try:
        ckpt = torch.load(ckpt_path, map_location="cpu", weights_only=False)
    except (
        Exception
    ) as exc:  # truncated / damaged: Lightning would fail with a bare unpickling error
        raise error(
            f"ckpt_path={ckpt_path} cannot be read ({type(exc).__name__}: {exc}); the file "
            "is damaged: resume from another checkpoints/*.ckpt of the run (best-*, "
            "crash.ckpt) or start a new run dir"
        ) from exc
    old = (ckpt.get("hyper_parameters") or {}).get("cfg") or {}
    diff = config_diff(old, cfg)
    bad = {k: v for k, v in diff.items() if _is_identity(k)}
    if bad:
        lines = [f"  {k}: {o!r} in the checkpoint, {n!r} now" for k, (o, n) in bad.items()]
        raise error(
            f"ckpt_path={ckpt_path} was trained with another config; resuming it would train a "
            f"different model into the same run. Differing keys:\n"
            + "\n".join(lines)
            + "\nDrop those overrides to continue this run, or start a new run dir "
            "(hydra.run.dir=...) without ckpt_path."
        )
    allowed = {
        k: v
        for k, v in diff.items()
        if not k.startswith(("paths.", "run_info.", "ckpt_path", "logger.", "teacher.ckpt"))
    }
    for k, (o, n) in allowed.items():
        log.warning("resuming %s with %s changed: %r -> %r", ckpt_path, k, o, n)
    return allowed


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
