"""Run and sweep directories -> tidy pandas DataFrames and the paper's tables (for notebooks).

A run dir is any directory holding ``metrics.json`` (the training record, ``inmp.jobs.record``),
``eval.json`` (``python -m inmp.evaluate``) or a Hydra ``.hydra/`` of a training job; they are
found recursively under the given roots, so single runs, sweep dirs and whole output trees work.

``collect(*roots) -> Results(runs, failures)``:

- ``runs``: one row per run dir: run_dir, sweep, job_num, experiment, variant (the letter of a
  ``+ablation=X`` override, else None), seed, stage, status, error, source, then one column per
  metric. Metrics from ``eval.json`` win over the training-time validation metrics of
  ``metrics.json`` (whose ``val/`` prefix is dropped); ``source`` says which were used
  ("eval", "train", "eval+train" or None).
  ``duplicate_of``: the run dir kept for the same training config and seed (``run_fingerprint``),
  e.g. the teacher a student sweep trained (``teacher.ckpt=auto``) and the ``inmp_t`` job of the
  same sweep; the tables average each config-and-seed once (the evaluated one, else the newest).
- ``failures``: run_dir, experiment, seed, file, error for every failed job: a record with
  status failed, an unreadable or truncated json, or a training job dir without its record.
  Each is also reported with a warning; the rest still builds.

The tables (``table1_detection`` .. ``table4_ablation``, plus ours only:
``table2b_prediction_floors`` and ``table_planning``) live in ``inmp.report.tables``.

    python -m inmp.report.results DIR [DIR ...] [--table 1|2|2b|plan|3|4|all] [--markdown]
        [--save OUT_DIR]
"""

from __future__ import annotations

import argparse
import hashlib
import json
import re
import warnings
from dataclasses import dataclass
from pathlib import Path

import pandas as pd
from omegaconf import OmegaConf

from inmp.jobs.guard import GUARD_DIR
from inmp.jobs.record import RECORD_FILE
from inmp.report.tables import TABLES, TITLES, to_markdown

EVAL_FILE = "eval.json"
ID_COLUMNS = (
    "run_dir",
    "sweep",
    "job_num",
    "experiment",
    "variant",
    "seed",
    "stage",
    "status",
    "error",
    "source",
    "duplicate_of",
)
FAILURE_COLUMNS = ("run_dir", "experiment", "seed", "file", "error")
_ABLATION = re.compile(r"^\+{0,2}ablation=(\w+)$")


class ResultsWarning(UserWarning):
    """A run dir that could not be read or whose job failed (the tables leave it out)."""


@dataclass
class Results:
    """``runs`` (one row per run dir) and ``failures`` (one row per failed job or bad file)."""

    runs: pd.DataFrame
    failures: pd.DataFrame


def find_run_dirs(*roots: str | Path) -> list[Path]:
    """Directories under ``roots`` (included) with metrics.json, eval.json or a training job's
    .hydra/."""
    found: set[Path] = set()
    for root in map(Path, roots):
        if not root.is_dir():
            raise FileNotFoundError(
                f"results dir {root} does not exist; pass a run, sweep or outputs dir"
            )
        for name in (RECORD_FILE, EVAL_FILE):
            found.update(p.parent for p in root.rglob(name) if p.is_file())
        found.update(p.parent for p in root.rglob(".hydra") if _is_training_job(p))
    # a backup of a completed run kept while a new job runs in its dir is not a run of its own
    return sorted(d for d in found if GUARD_DIR not in d.parts)


def _is_training_job(hydra_dir: Path) -> bool:
    """Whether a .hydra/ belongs to ``python -m inmp.train`` (evaluate jobs have their own)."""
    try:
        return OmegaConf.load(hydra_dir / "hydra.yaml").hydra.job.name == "train"
    except Exception:  # noqa: BLE001 - any unreadable hydra.yaml means "not a job we know"
        return False


def _read_json(path: Path) -> tuple[dict | None, str | None]:
    """(record, None) or (None, why it could not be read)."""
    try:
        rec = json.loads(path.read_text())
    except FileNotFoundError:
        return None, f"{path.name} is missing (the job was killed, or is still running)"
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        return None, f"{path.name} is unreadable or truncated ({type(exc).__name__}: {exc})"
    if not isinstance(rec, dict):
        return None, f"{path.name} holds a {type(rec).__name__}, not a record object"
    return rec, None


# config keys that say where and how a run was stored or logged, not what it trained (unlike
# the teacher key, batch_size and flow stay: they change what a student trains on)
_BOOKKEEPING = ("task_name", "tags", "logger", "callbacks", "paths", "run_info")
_BOOKKEEPING_IN = {
    "data": ("cache_dir", "num_workers", "pin_memory", "persistent_workers"),
    "trainer": ("enable_progress_bar", "log_every_n_steps"),
}
_BOOKKEEPING_SYNTHETIC = ("gen_workers", "cache_size")


def run_fingerprint(config: dict | None) -> str | None:
    """Hash of a training record's resolved config without its bookkeeping keys: two run dirs
    with the same fingerprint trained the same model (seed included). None without a config.

    A teacher's own ``teacher`` group (what it would distil from) says nothing about it; a
    student's ``teacher.ckpt`` counts by its key dir under ``paths.teachers_dir`` (the same
    auto-trained teacher under another output root is the same teacher); ``ckpt_path`` counts
    unless it is null or ``last`` (resuming the run's own checkpoint)."""
    if not config:
        return None
    blob = {k: v for k, v in config.items() if k not in _BOOKKEEPING}
    for group, keys in _BOOKKEEPING_IN.items():
        if isinstance(blob.get(group), dict):
            blob[group] = {k: v for k, v in blob[group].items() if k not in keys}
    if isinstance((blob.get("data") or {}).get("synthetic"), dict):
        blob["data"]["synthetic"] = {
            k: v for k, v in blob["data"]["synthetic"].items() if k not in _BOOKKEEPING_SYNTHETIC
        }
    if blob.get("ckpt_path") in (None, "last"):
        blob.pop("ckpt_path", None)
    if blob.get("stage") == "teacher":
        blob.pop("teacher", None)
    elif isinstance(blob.get("teacher"), dict) and blob["teacher"].get("ckpt"):
        tdir = str((config.get("paths") or {}).get("teachers_dir") or "")
        ckpt = str(blob["teacher"]["ckpt"])
        if tdir and ckpt.startswith(tdir.rstrip("/") + "/"):
            blob["teacher"] = {**blob["teacher"], "ckpt": ckpt[len(tdir.rstrip("/")) + 1 :]}
    return hashlib.sha1(json.dumps(blob, sort_keys=True, default=str).encode()).hexdigest()


def mark_duplicates(rows: list[dict], fingerprints: list[str | None]) -> None:
    """Set ``duplicate_of`` on every row but one per fingerprint: the kept one completed, then has
    an evaluation, then has the newest record."""
    groups: dict[str, list[int]] = {}
    for i, fp in enumerate(fingerprints):
        if fp is not None:
            groups.setdefault(fp, []).append(i)

    def rank(i: int) -> tuple:
        r, record = rows[i], Path(rows[i]["run_dir"]) / RECORD_FILE
        return (
            r.get("status") == "completed",
            str(r.get("source") or "").startswith("eval"),
            record.stat().st_mtime if record.exists() else 0.0,
        )

    for members in groups.values():
        if len(members) > 1:
            keep = max(members, key=rank)
            for i in members:
                if i != keep:
                    rows[i]["duplicate_of"] = rows[keep]["run_dir"]


def variant_of(overrides) -> str | None:
    """The Table 4 variant letter of a job's Hydra overrides (``+ablation=b`` -> "b")."""
    for o in overrides or []:
        m = _ABLATION.match(str(o).strip())
        if m:
            return m.group(1)
    return None


def _numeric(metrics: dict, prefix: str = "") -> dict[str, float]:
    """The numeric entries of a metrics dict (None -> NaN), ``prefix`` stripped from the keys."""
    out = {}
    for k, v in (metrics or {}).items():
        if v is None or (isinstance(v, (int, float)) and not isinstance(v, bool)):
            out[k.removeprefix(prefix)] = float("nan") if v is None else float(v)
    return out


def _experiment(rec: dict, ev: dict | None) -> str | None:
    """The record's experiment; a teacher planning with f_NI (trained for NINMP-S students by
    ``teacher.ckpt=auto``) is ``ninmp_t``, not the paper's INMP-T, and in no table."""
    exp = rec.get("experiment") or (ev or {}).get("experiment")
    planner = ((rec.get("config") or {}).get("planner") or {}).get("mode")
    return "ninmp_t" if exp == "inmp_t" and planner == "non_interactive" else exp


def load_run(run_dir: str | Path) -> tuple[dict, list[dict]]:
    """One run dir -> (its row, its failures); the row's ``_config`` is the training config."""
    run_dir = Path(run_dir)
    rec, rec_err = _read_json(run_dir / RECORD_FILE)
    ev, ev_err = _read_json(run_dir / EVAL_FILE) if (run_dir / EVAL_FILE).exists() else (None, None)
    if rec is None and ev is not None:
        rec_err = None  # an evaluation of a checkpoint outside a training run dir
    rec = rec or {}
    cfg = (ev or {}).get("config") or {}
    row = {
        "run_dir": str(run_dir),
        "sweep": rec.get("sweep"),
        "job_num": rec.get("job_num"),
        "experiment": _experiment(rec, ev),
        # a teacher trained for a student (teacher.ckpt=auto) records that student's overrides
        "variant": None if rec.get("stage") == "teacher" else variant_of(rec.get("overrides")),
        "seed": rec.get("seed", cfg.get("seed")),
        "stage": rec.get("stage"),
        "status": rec.get("status"),
        "error": rec.get("error"),
        "duplicate_of": None,
        "_config": rec.get("config"),
    }
    failures = []

    def fail(file: str, error: str) -> None:
        failures.append(
            {
                "run_dir": str(run_dir),
                "experiment": row["experiment"],
                "seed": row["seed"],
                "file": file,
                "error": error,
            }
        )

    if rec_err:
        row.update(status="failed", error=rec_err)
        fail(RECORD_FILE, rec_err)
    elif rec and rec.get("status") != "completed":
        fail(RECORD_FILE, str(rec.get("error") or f"status={rec.get('status')!r}"))
    train = _numeric(rec.get("metrics"), "val/")
    evals = {}
    if ev_err:
        fail(EVAL_FILE, ev_err)
    elif ev is not None and ev.get("status") != "completed":
        fail(EVAL_FILE, f"evaluation ({ev.get('kind')}) failed: {ev.get('error')}")
    elif ev is not None:
        evals = {**_numeric(ev.get("metrics")), **_episode_columns(ev)}
        if row["status"] is None:
            row["status"] = "completed"
    used_train = bool(set(train) - set(evals))
    row["source"] = (
        ("eval+train" if used_train else "eval") if evals else ("train" if train else None)
    )
    row.update(train)
    row.update(evals)
    return row, failures


def _episode_columns(ev: dict) -> dict:
    """What the tables pool over episodes: ``episodes`` (count) and ``RL_episodes``
    [(time on the route, driving time)] per closed-loop episode of an eval.json."""
    eps = ev.get("episodes")
    out: dict = {}
    count = (ev.get("metrics") or {}).get("episodes")
    if isinstance(eps, list) and eps and all(isinstance(e, dict) for e in eps):
        count = len(eps) if count is None else count
        if all("on_route_time" in e and "drive_time" in e for e in eps):
            out["RL_episodes"] = [(float(e["on_route_time"]), float(e["drive_time"])) for e in eps]
    elif isinstance(eps, int) and count is None:
        count = eps
    if count is not None:
        out["episodes"] = int(count)
    return out


def collect(*roots: str | Path, warn: bool = True) -> Results:
    """Every run dir under ``roots`` -> Results(runs, failures); a bad dir never stops the rest."""
    rows, failures = [], []
    for d in find_run_dirs(*roots):
        row, fails = load_run(d)
        rows.append(row)
        failures += fails
    mark_duplicates(rows, [run_fingerprint(r.pop("_config")) for r in rows])
    if warn:
        for f in failures:
            warnings.warn(
                f"{f['run_dir']}: {f['file']}: {f['error']}", ResultsWarning, stacklevel=2
            )
    runs = pd.DataFrame(rows, columns=None if rows else list(ID_COLUMNS))
    for c in ID_COLUMNS:
        if c not in runs:
            runs[c] = None
    metric_cols = sorted(c for c in runs.columns if c not in ID_COLUMNS)
    return Results(
        runs[list(ID_COLUMNS) + metric_cols], pd.DataFrame(failures, columns=list(FAILURE_COLUMNS))
    )


def all_tables(runs: pd.DataFrame) -> dict[str, pd.DataFrame]:
    """{"1": Table 1, "2": Table 2, "2b": its floors, "plan": planning, "3", "4"} of a runs
    DataFrame."""
    return {k: f(runs) for k, f in TABLES.items()}


def main(argv: list[str] | None = None) -> None:
    """``python -m inmp.report.results DIR... [--table N]``: print the paper's tables."""
    ap = argparse.ArgumentParser(description="Print the paper's tables from run / sweep dirs.")
    ap.add_argument("dirs", nargs="+", type=Path, help="run, sweep or outputs directories")
    ap.add_argument("--table", default="all", choices=(*TABLES, "all"))
    ap.add_argument("--markdown", action="store_true", help="GitHub markdown instead of plain text")
    ap.add_argument(
        "--save",
        type=Path,
        metavar="DIR",
        help="also write table<N>.csv / table<N>.md, runs.csv and failures.csv there",
    )
    args = ap.parse_args(argv)
    try:
        res = collect(*args.dirs, warn=False)
    except FileNotFoundError as exc:
        ap.error(str(exc))
    keys = list(TABLES) if args.table == "all" else [args.table]
    with pd.option_context("display.width", 200, "display.max_columns", 50, "display.precision", 2):
        if args.save:
            args.save.mkdir(parents=True, exist_ok=True)
            res.runs.to_csv(args.save / "runs.csv", index=False)
            res.failures.to_csv(args.save / "failures.csv", index=False)
        for k in keys:
            t = TABLES[k](res.runs)
            print(f"## {TITLES[k]}\n\n{to_markdown(t) if args.markdown else t.to_string()}\n")
            if args.save:
                t.to_csv(args.save / f"table{k}.csv")
                (args.save / f"table{k}.md").write_text(f"## {TITLES[k]}\n\n{to_markdown(t)}\n")
        print(f"{len(res.runs)} run dirs, {len(res.failures)} failures")
        if len(res.failures):
            print(
                to_markdown(res.failures.set_index("run_dir"))
                if args.markdown
                else res.failures.to_string(index=False)
            )


if __name__ == "__main__":
    main()
