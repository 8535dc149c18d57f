"""The CSV log of a run keeps its history across a resume (issue 11).

Lightning's CSV writer deletes ``metrics.csv`` when it opens a log dir that has one, so a run
resumed with ``ckpt_path=last`` lost every row before the restart. ``ResumableCSVLogger``
keeps the file; ``CsvHistory`` (a callback) drops the rows logged *after* the checkpoint the
run resumes from (steps >= its global step: they are logged again) and flushes the log at every
validation, so the checkpoint written then never runs ahead of the rows on disk after a
``kill -9``. A fresh start (global step 0) drops every row: the old behaviour.
"""

from __future__ import annotations

import csv
import os

import lightning as L
from lightning.pytorch.loggers import CSVLogger
from lightning.pytorch.loggers.csv_logs import ExperimentWriter
from lightning.pytorch.loggers.logger import rank_zero_experiment


class _KeepingWriter(ExperimentWriter):
    def _check_log_dir_exists(self) -> None:
        # instead of deleting metrics.csv: continue it with its columns
        if os.path.isfile(self.metrics_file_path):
            with open(self.metrics_file_path, newline="") as f:
                self.metrics_keys = list(csv.DictReader(f).fieldnames or [])

    def drop_from(self, step: int) -> int:
        """Remove the rows of steps >= ``step`` (atomically); returns how many were kept."""
        if not os.path.isfile(self.metrics_file_path):
            return 0
        with open(self.metrics_file_path, newline="") as f:
            rows = [r for r in csv.DictReader(f) if r.get("step") and int(float(r["step"])) < step]
        tmp = self.metrics_file_path + ".tmp"
        with open(tmp, "w", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=self.metrics_keys)
            writer.writeheader()
            writer.writerows(rows)
        os.replace(tmp, self.metrics_file_path)
        return len(rows)


class ResumableCSVLogger(CSVLogger):
    """``CSVLogger`` whose ``metrics.csv`` survives a resume (see module doc)."""

    @property
    @rank_zero_experiment
    def experiment(self) -> _KeepingWriter:
        if self._experiment is None:
            self._fs.makedirs(self.root_dir, exist_ok=True)
            self._experiment = _KeepingWriter(log_dir=self.log_dir)
        return self._experiment


class CsvHistory(L.Callback):
    """Trims a resumed CSV log to the checkpoint's step; flushes it at every validation."""

    def on_train_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        for lg in self._csv(trainer):
            lg.experiment.drop_from(trainer.global_step)

    def on_validation_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        for lg in self._csv(trainer):
            lg.save()

    @staticmethod
    def _csv(trainer: L.Trainer) -> list[ResumableCSVLogger]:
        if not trainer.is_global_zero:
            return []
        return [lg for lg in trainer.loggers if isinstance(lg, ResumableCSVLogger)]
