"""The ``sdv_prior`` stage (inmp.jobs.sdv_prior): a tiny student's SDV energies fitted on its
train windows and one DAgger iteration of its own closed loop, attached as the run's final
model; and the configs it refuses."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir

from inmp.jobs.checkpoint import last_or_best, run_checkpoint
from inmp.jobs.config import ConfigError, check_config, conf_dir
from inmp.jobs.sdv_prior import check_sdv_prior, run_sdv_prior, stage_config

TINY = ["data=synthetic_tiny", "model=tiny", "logger=csv", "data.batch_size=2"]
STAGE = [
    "sdv_prior=dagger",
    "sdv_prior.enabled=true",
    "sdv_prior.collect.num_workers=0",
    "sdv_prior.collect.batch_size=2",
    "sdv_prior.collect.val=true",
    "sdv_prior.rollout.episodes=2",
    "sdv_prior.rollout.vehicles=[8]",
    "sdv_prior.rollout.duration_s=5",
    "sdv_prior.rollout.workers=1",
    "sdv_prior.fit.hidden=8",
    "sdv_prior.fit.steps=4",
    "sdv_prior.fit.draws=1",
    "sdv_prior.fit.batch=4",
    "sdv_prior.fit.log_every=2",
]


def compose_train(*overrides: str):
    with initialize_config_dir(str(conf_dir()), version_base="1.3"):
        return compose("train", overrides=list(overrides))


@pytest.fixture(scope="module")
def trained(env) -> Path:
    """A tiny INMP-S-ND after 3 steps (its SDV is bad at driving: every path of the stage runs)."""
    run_dir = Path(env["INMP_OUTPUT_ROOT"]) / "tiny_run"
    args = ["experiment=inmp_s_nd", *TINY, "trainer.max_steps=3", "trainer.val_check_interval=3"]
    args += ["data.num_workers=0", "trainer.limit_val_batches=2", f"hydra.run.dir={run_dir}"]
    proc = subprocess.run(
        [sys.executable, "-m", "inmp.train", *args],
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
        cwd=str(Path(env["INMP_OUTPUT_ROOT"]).parent),
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    return run_dir


def test_the_stage_is_opt_in_and_the_tests_switch_it_off():
    assert compose_train().sdv_prior == {"enabled": False}  # the main job: off (its 40 min)
    assert os.environ["INMP_SDV_PRIOR"] == "false"  # tests/conftest.py
    cfg = compose_train("sdv_prior=dagger")
    assert cfg.sdv_prior.rollout.episodes == 40 and cfg.sdv_prior.enabled is False
    for exp in ("inmp_t", "ego_mlp", "cil", "vtp"):  # not INMP students: none
        assert compose_train(f"experiment={exp}").sdv_prior == {"enabled": False}


@pytest.mark.slow
def test_the_stage_attaches_energies_fitted_on_train_and_dagger_windows(trained, monkeypatch):
    monkeypatch.setenv("INMP_CACHE_DIR", str(trained.parent.parent / "cache"))
    cfg = compose_train("experiment=inmp_s_nd", *TINY, *STAGE)
    check_config(cfg)
    dest = run_sdv_prior(cfg, trained)
    assert dest == trained / "checkpoints" / "sdv_prior.ckpt"
    rec = json.loads((trained / "sdv_prior.json").read_text())
    assert rec["rollout"]["episodes"] == 2 and set(rec["seconds"]) == {"collect", "rollout", "fit"}
    # 5-s episodes, a 2-s past, labels at 1 Hz: t0 = 2, 3, 4 s at most, one per label
    assert 1 <= rec["rollout"]["windows"] <= 2 * 3
    assert set(rec["fit_val"]) == {"argmin", "best", "random"}
    ck = torch.load(dest, weights_only=False)
    terms = torch.load(trained / "checkpoints" / "sdv_prior_terms.pt", weights_only=False)
    model = ck["hyper_parameters"]["cfg"]["model"]
    assert model["route_ahead"]["hidden"] == 8 and model["route_ahead"]["gaps"] is True
    assert model["ego_history"] == {**model["ego_history"], "hidden": 8, "lateral": False}
    assert model["sampler"]["ego"]["follow_route"] is True
    for name in ("E_m", "E_h"):
        w = terms["terms"][name]["mlp.4.weight"]
        assert torch.equal(ck["state_dict"][f"net.{name}.mlp.4.weight"], 2.0 * w)
        assert torch.equal(
            ck["state_dict"][f"net.{name}.mlp.0.weight"], terms["terms"][name]["mlp.0.weight"]
        )
    last = torch.load(trained / "checkpoints" / "last.ckpt", weights_only=False)
    shared = set(last["state_dict"]) & set(ck["state_dict"])
    assert all(torch.equal(last["state_dict"][k], ck["state_dict"][k]) for k in shared)
    # the run dir now stands for the attached model, until a newer last.ckpt
    assert run_checkpoint(trained) == dest
    os.utime(trained / "checkpoints" / "last.ckpt")
    assert last_or_best(trained / "checkpoints") == trained / "checkpoints" / "last.ckpt"


def test_the_stage_alone_reads_the_runs_config_and_typed_overrides(trained):
    cfg = stage_config(trained, ["sdv_prior.scale=3", "sdv_prior.fit.steps=7"])
    assert (
        cfg.sdv_prior.enabled is True and cfg.sdv_prior.scale == 3 and cfg.sdv_prior.fit.steps == 7
    )
    assert cfg.stage == "student" and cfg.data.synthetic.splits.train == [0, 3]
    for bad in ("scale=3", "sdv_prior.fit.stepz=7", "sdv_prior.scale"):
        with pytest.raises(SystemExit, match="override"):
            stage_config(trained, [bad])
    with pytest.raises(SystemExit, match="no checkpoints/last.ckpt"):
        stage_config(trained / "nowhere", [])


def test_a_students_teacher_runs_without_the_stage():
    """The teacher a student with the stage trains (teacher.ckpt=auto) gets experiment/inmp_t's
    sdv_prior=none under its group's key, so its own config checks pass."""
    from omegaconf import open_dict

    from inmp.jobs.teacher import teacher_config

    cfg = compose_train(*TINY, "sdv_prior=dagger", "sdv_prior.enabled=true")
    with open_dict(cfg):
        cfg.run_info = {"overrides": []}
    teacher = teacher_config(cfg)
    assert teacher.stage == "teacher" and teacher.sdv_prior.enabled is False
    assert "enabled" not in teacher and cfg.sdv_prior.enabled is True
    check_config(teacher)


def test_the_stage_refuses_what_it_cannot_do(capsys):
    base = ["experiment=inmp_s_nd", *TINY, "sdv_prior=dagger", "sdv_prior.enabled=true"]
    check_config(compose_train(*base))
    clash = compose_train(
        *base, "sdv_prior.rollout.seed_start=30010", "final_eval.closed_loop_episodes=40"
    )
    with pytest.raises(ConfigError, match="held out of final_eval's 30000..30039"):
        check_sdv_prior(clash, ConfigError)
    with pytest.raises(ConfigError, match="choose the stage with sdv_prior=dagger"):
        check_config(compose_train(*TINY, "sdv_prior.enabled=true"))
    bad = compose_train(*base, "sdv_prior.fit.actors=both")
    with pytest.raises(ConfigError, match="sdv_prior.fit: fit.actors='both'"):
        check_config(bad)
    teacher = compose_train(*base, "stage=teacher")
    with pytest.raises(ConfigError, match="trains a teacher: set sdv_prior=none"):
        check_sdv_prior(teacher, ConfigError)
    nus = compose_train(*base, "data.source=nuscenes")
    check_sdv_prior(nus, ConfigError)  # no closed loop there: skipped, said once
    assert run_sdv_prior(nus, Path("/nonexistent")) is None
    assert "sdv_prior: skipped" in capsys.readouterr().out
