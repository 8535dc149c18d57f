"""Config discipline: every experiment composes; bad combinations fail with one clear error."""

from __future__ import annotations

import pytest
from omegaconf import OmegaConf

from inmp.jobs.config import ConfigError, check_config
from tests.helpers.compose import compose
from tests.helpers.experiments import experiments


@pytest.mark.parametrize("exp", experiments())
def test_experiments_compose_and_resolve(exp, tmp_path):
    cfg = compose([f"experiment={exp}", "data=synthetic_tiny", "model=tiny"], tmp_path)
    OmegaConf.resolve(cfg)
    check_config(cfg)
    assert cfg.experiment_name == exp
    assert cfg.model.bev.use_flow == (exp == "inmp_t")
    assert cfg.planner.mode == ("non_interactive" if exp == "ninmp_s" else "interactive")
    # the data's image size and grid follow the network preset
    assert list(cfg.data.image_size) == list(cfg.model.bev.image_size)


def test_distillation_toggle_on_teacher_is_one_clear_error(tmp_path):
    cfg = compose(["experiment=inmp_t", "loss.dp=true"], tmp_path)
    with pytest.raises(ConfigError, match=r"loss\.dp=true is a distillation term.*inmp_t"):
        check_config(cfg)


def test_student_without_teacher_is_one_clear_error(tmp_path):
    cfg = compose(["experiment=inmp_s", "teacher.ckpt=null"], tmp_path)
    with pytest.raises(ConfigError, match=r"teacher\.ckpt=null"):
        check_config(cfg)


def test_blank_cameras_only_for_the_ego_mlp_and_no_future_route_on_nuscenes(tmp_path):
    with pytest.raises(ConfigError, match=r"data\.images=false.*experiment=inmp_s reads them"):
        check_config(compose(["experiment=inmp_s", "+data.images=false"], tmp_path))
    with pytest.raises(ConfigError, match=r"data\.images=false.*experiment=cil"):
        check_config(compose(["experiment=cil", "+data.images=false"], tmp_path))
    check_config(compose(["experiment=ego_mlp", "data.images=false"], tmp_path))
    nus = ["experiment=ego_mlp", "data=nuscenes", "baseline.route=true"]
    with pytest.raises(ConfigError, match=r"baseline\.route=false"):
        check_config(compose(nus, tmp_path))
    check_config(compose([*nus[:2], "baseline.route=false"], tmp_path))


def test_teacher_init_without_a_teacher_is_one_clear_error(tmp_path):
    off = ["loss.do=false", "loss.dp=false", "loss.df=false", "teacher.ckpt=null"]
    cfg = compose(["experiment=inmp_s", *off], tmp_path)
    assert cfg.teacher.init_student  # the default of a distilled student
    with pytest.raises(ConfigError, match=r"teacher\.init_student=false"):
        check_config(cfg)
    check_config(compose(["experiment=inmp_s", *off, "teacher.init_student=false"], tmp_path))
    assert not compose(["experiment=inmp_s_nd"], tmp_path).teacher.init_student


def test_unknown_key_is_rejected(tmp_path):
    with pytest.raises(Exception, match="not_a_key"):
        compose(["loss.not_a_key=1"], tmp_path)


def test_ablation_variants_set_the_toggles(tmp_path):
    want = {
        "a": (False, False, False),
        "b": (True, True, False),
        "c": (True, False, True),
        "d": (False, True, True),
        "e": (True, True, True),
    }
    for v, (do, dp, df) in want.items():
        cfg = compose(["experiment=inmp_s", f"+ablation={v}"], tmp_path)
        assert (cfg.loss.do, cfg.loss.dp, cfg.loss.df) == (do, dp, df)
        assert cfg.teacher.init_student == (v != "a")  # (a) has no teacher to start from
        check_config(cfg)


def test_debug_fast_shortens_the_run(tmp_path):
    cfg = compose(["debug=fast", "data=synthetic_tiny", "model=tiny"], tmp_path)
    assert cfg.trainer.max_steps == 4 and cfg.trainer.limit_val_batches == 2
    check_config(cfg)


def test_tiny_data_helper_matches_the_config(tmp_path):
    from tests.helpers.tiny_data import GRID, IMAGE_SIZE, WINDOW

    cfg = compose(["data=synthetic_tiny", "model=tiny"], tmp_path)
    OmegaConf.resolve(cfg)
    assert list(cfg.data.image_size) == IMAGE_SIZE and dict(cfg.data.grid) == GRID
    assert dict(cfg.data.window) == WINDOW  # past / future follow the model (interpolated)


def test_conf_dir_names_the_editable_install_when_conf_is_missing(tmp_path, monkeypatch):
    from inmp.jobs.config import conf_dir

    real = conf_dir()
    assert (real / "train.yaml").is_file() and real.parent.joinpath("src").is_dir()
    monkeypatch.setenv("INMP_CONF_DIR", str(tmp_path))  # what a non-editable install sees
    with pytest.raises(ConfigError, match=r"pip install -e \.") as err:
        conf_dir()
    assert str(tmp_path) in str(err.value) and "INMP_CONF_DIR" in str(err.value)
    monkeypatch.setenv("INMP_CONF_DIR", str(real))
    assert conf_dir() == real
