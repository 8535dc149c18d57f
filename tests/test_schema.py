"""The model / planner groups are the constructors' arguments (inmp.jobs.schema): every field
written out, a typo fails at composition, and configs of the old layout upgrade exactly."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import yaml
from hydra.errors import ConfigCompositionException
from omegaconf import OmegaConf

from inmp.jobs.config import ConfigError, check_config, conf_dir, group_config
from inmp.jobs.legacy import is_legacy, upgrade, upgrade_model, upgrade_planner
from inmp.jobs.schema import ModelSchema, PlannerSchema, build_net, signature_schema, typed
from inmp.model.sampler import TrajectorySampler
from tests.helpers.compose import compose

LEGACY = json.loads((Path(__file__).parent / "helpers" / "legacy_configs.json").read_text())


def _fields(schema: type) -> dict:
    """Schema -> nested dict of its field names (sub-schemas expanded)."""
    return _yaml_keys(OmegaConf.to_container(OmegaConf.structured(schema)))


def _yaml_keys(d: dict) -> dict:
    return {k: _yaml_keys(v) if isinstance(v, dict) else None for k, v in d.items()}


@pytest.mark.parametrize(
    "group, name",
    [(g, p.stem) for g in ("model", "planner") for p in sorted((conf_dir() / g).glob("*.yaml"))],
)
def test_every_group_file_writes_out_exactly_the_constructor_arguments(group, name):
    raw = yaml.safe_load((conf_dir() / group / f"{name}.yaml").read_text())
    assert raw.pop("defaults") == ["_schema", "_self_"]
    schema = {"model": ModelSchema, "planner": PlannerSchema}[group]
    want = _fields(schema)
    got = _yaml_keys(raw)
    if group == "model":  # sampler.ego holds only the fields node 0 overrides
        assert isinstance(raw["sampler"]["ego"], (dict, type(None)))
        got["sampler"]["ego"] = want["sampler"]["ego"] = None
    assert got == want
    group_config(group, name)  # and every value has the schema's type


def test_schema_fields_are_the_signature():
    def f(a: int, b: float | None = None, c: tuple[int, int] = (1, 2), *args, **kw) -> None:
        """A toy constructor."""

    node = OmegaConf.structured(signature_schema(f, "F", exclude=("c",)))
    assert list(node) == ["a", "b"]
    assert OmegaConf.is_missing(node, "a") and OmegaConf.is_missing(node, "b")
    s = OmegaConf.structured(signature_schema(TrajectorySampler, "S", target=True))
    assert s._target_ == "inmp.model.sampler.TrajectorySampler"
    assert list(s)[:3] == ["_target_", "num_candidates", "future"] and "K" not in list(s)
    with pytest.raises(ValueError, match="not arguments"):
        signature_schema(f, "G", nested={"zz": dict})


def test_a_typo_fails_at_composition_and_a_missing_field_names_itself(tmp_path):
    with pytest.raises(ConfigCompositionException, match="num_candiates"):
        compose(["model=tiny", "model.sampler.num_candiates=8"], tmp_path)
    with pytest.raises(ConfigCompositionException, match="lbp_iters"):
        compose(["planner.lbp_iters=3"], tmp_path)
    cfg = compose(["model=tiny", "model.head_hidden=???"], tmp_path)
    with pytest.raises(ConfigError, match=r"model\.head_hidden: Missing mandatory value"):
        check_config(cfg)
    m = group_config("model", "tiny")
    with pytest.raises(ValueError, match=r"model\.max_actors.*conf/model/cpu.yaml"):
        typed({k: v for k, v in m.items() if k != "max_actors"}, ModelSchema, "model")
    with pytest.raises(ValueError, match=r"model\.head_hidden.*could not be converted"):
        build_net({**m, "head_hidden": "wide"}, group_config("planner", "interactive"))
    # a constructor's own check stays a ValueError, with its message
    with pytest.raises(ValueError, match="divisible by stride"):
        build_net(
            {**m, "bev": {**m["bev"], "image_size": [30, 88]}},
            group_config("planner", "interactive"),
        )


def test_build_net_builds_what_the_yaml_says():
    m = group_config("model", "cpu", {"sampler": {"num_candidates": 7}})
    net = build_net(m, group_config("planner", "non_interactive"))
    assert net.sampler.K == 7 and net.sampler.F == 8 and net.sampler.stratified
    assert net.sampler.ego is not None and net.sampler.ego.accel_range == [-5.0, 3.0]
    assert net.bev_cfg.grid.shape == (64, 64) and net.bev_cfg.depth == (2.0, 34.0, 1.0)
    assert net.anchor_cfg.vel_scale == 10.0 and net.anchor_cfg.sizes[1][2] == pytest.approx(
        1.5708, abs=1e-4
    )
    assert net.planner_cfg["mode"] == "non_interactive" and net.planner_cfg["iters"] == 5
    assert net.detection_cfg == {
        "score_thresh": 0.2,
        "nms_iou": 0.2,
        "max_det": 64,
        "pre_nms_topk": 1000,
    }
    assert net.E_g.eval_weight == 3.0 and net.E_a.mlp[0].out_features == 64


@pytest.mark.parametrize("case", sorted(LEGACY))
def test_old_layout_configs_upgrade_to_todays_files(case):
    """The resolved model / planner configs of commit 4bdf42d (before this layout) upgrade to
    exactly what today's files compose, for the cpu, tiny and paper presets."""
    old = LEGACY[case]
    assert is_legacy(old["model"])
    overrides = dict(kv.split("=") for kv in case.split())
    name = overrides.get("model", "cpu")
    use_flow = overrides.get("experiment") == "inmp_t"
    want = group_config("model", name, {"bev": {"use_flow": use_flow}})
    assert upgrade_model(old["model"]) == want
    planner = overrides.get("planner", "interactive")
    assert upgrade_planner(old["planner"]) == group_config("planner", planner)
    new = upgrade(old)
    assert not is_legacy(new["model"]) and upgrade(new) is new


def test_a_checkpoint_config_of_the_old_layout_builds_the_same_network():
    from inmp.lit.modules import StudentModule, TeacherModule

    old = LEGACY["experiment=inmp_t model=tiny"]
    loss = yaml.safe_load((conf_dir() / "loss" / "default.yaml").read_text())
    cfg = {
        **old,
        "seed": 0,
        "loss": {**loss, "do": False, "dp": False, "df": False},
        "optim": {"lr": 1e-4, "weight_decay": 0.0, "scheduler": "none"},
        "trainer": {"max_steps": 1},
    }
    teacher = TeacherModule(cfg)
    assert teacher.net.use_flow and teacher.cfg["model"]["bev"]["use_flow"] is True
    fresh = TeacherModule({**cfg, **upgrade(cfg)})
    assert teacher.state_dict().keys() == fresh.state_dict().keys()
    assert not StudentModule({**cfg, "model": {**old["model"], "use_flow": False}}).net.use_flow
    with pytest.raises(ValueError, match="model.bev.use_flow=true"):
        TeacherModule({**cfg, "model": {**old["model"], "use_flow": False}})
