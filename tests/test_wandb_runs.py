"""One wandb run per job (issue 11): the auto-trained teacher and every job of a ``-m`` sweep
get their own offline run (own dir, id, config, group and name), read back from the runs'
``.wandb`` files; a resumed job continues its run."""

from __future__ import annotations

import json
import os
import struct
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow

ARGS = [
    "experiment=inmp_s",
    "data=synthetic_tiny",
    "model=tiny",
    "logger=wandb",
    "trainer.limit_val_batches=1",
    "trainer.max_steps=2",
    "trainer.val_check_interval=2",
]


def wandb_records(path: Path):
    """The protobuf records of an offline ``run-<id>.wandb`` file (a LevelDB-style log:
    7-byte ``:W&B`` header, 32 KiB blocks of chunks with a crc32 / length / type header)."""
    from wandb.proto import wandb_internal_pb2 as pb

    data = path.read_bytes()
    assert data[:4] == b":W&B", f"{path} is not a wandb log"
    pos, block, buf = 7, 32768, b""
    while pos + 7 <= len(data):
        left = block - pos % block
        _crc, n, kind = struct.unpack("<IHB", data[pos : pos + 7]) if left >= 7 else (0, 0, 0)
        if left < 7 or (kind == 0 and n == 0):  # block trailer / zero padding
            pos += left
            continue
        chunk, pos = data[pos + 7 : pos + 7 + n], pos + 7 + n
        buf = chunk if kind in (1, 2) else buf + chunk  # FULL/FIRST start, MIDDLE/LAST extend
        if kind in (1, 4):
            rec = pb.Record()
            rec.ParseFromString(buf)
            yield rec


def run_info(run_dir: Path) -> dict:
    """id, group, name, the logged training cfg and the number of history rows of one run."""
    (f,) = run_dir.glob("run-*.wandb")
    info: dict = {"history": 0}
    for rec in wandb_records(f):
        kind = rec.WhichOneof("record_type")
        if kind == "run":
            info.update(id=rec.run.run_id, group=rec.run.run_group, name=rec.run.display_name)
        elif kind == "config":
            for item in rec.config.update:
                if item.key == "cfg":
                    value = json.loads(item.value_json)
                    info["cfg"] = value.get("value", value)
        elif kind == "history":
            info["history"] += 1
    return info


def test_teacher_and_each_sweep_job_get_their_own_run(tmp_path):
    root = tmp_path / "outputs"
    env = {
        k: v for k, v in os.environ.items() if not k.startswith(("WANDB", "LOCAL_RANK", "MASTER_"))
    }
    env.update(
        INMP_OUTPUT_ROOT=str(root),
        INMP_CACHE_DIR=str(tmp_path / "cache"),
        WANDB_MODE="offline",
        OMP_NUM_THREADS="1",
        HOME=str(tmp_path),
        INMP_FINAL_EVAL_EPISODES="0",
    )
    sweep = tmp_path / "sweep"
    proc = subprocess.run(
        [sys.executable, "-m", "inmp.train", "-m", *ARGS, "seed=0,1", f"hydra.sweep.dir={sweep}"],
        env=env,
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    (teacher_dir,) = (root / "teachers").glob("*/wandb")
    dirs = {"teacher": teacher_dir, "job0": sweep / "0" / "wandb", "job1": sweep / "1" / "wandb"}
    runs = {}
    for label, d in dirs.items():
        offline = list(d.glob("offline-run-*"))
        assert len(offline) == 1, f"{label}: {offline}"
        runs[label] = run_info(offline[0])
    assert len({r["id"] for r in runs.values()}) == 3
    assert runs["teacher"]["cfg"]["stage"] == "teacher" and runs["teacher"]["group"] == "teachers"
    for j in (0, 1):
        r = runs[f"job{j}"]
        assert r["cfg"]["stage"] == "student" and r["cfg"]["seed"] == j
        assert r["group"] == "sweep" and r["name"] == f"inmp_s-{j}"
        assert r["history"] > 0  # the job's metrics went into its own run
    # a resumed job continues its run: the same id
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "inmp.train",
            *ARGS,
            "seed=0",
            "trainer.max_steps=4",
            "ckpt_path=last",
            f"hydra.run.dir={sweep / '0'}",
        ],
        env=env,
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    ids = {run_info(d)["id"] for d in (sweep / "0" / "wandb").glob("offline-run-*")}
    assert ids == {runs["job0"]["id"]}
