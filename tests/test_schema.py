"""The model / planner / loss / optim groups are the constructors' arguments (inmp.jobs.schema):
every field written out, a typo fails at composition, and configs of the old layout upgrade
exactly."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
import yaml
from hydra.errors import ConfigCompositionException
from omegaconf import OmegaConf

from inmp.jobs.config import ConfigError, check_config, conf_dir, group_config
from inmp.jobs.legacy import is_legacy, upgrade, upgrade_model, upgrade_planner
from inmp.jobs.schema import SCHEMAS, ModelSchema, build_net, signature_schema, typed
from inmp.lit.optim import OptimConfig, make_optimizer
from inmp.losses.config import LossConfig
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
    [(g, p.stem) for g in SCHEMAS for p in sorted((conf_dir() / g).glob("*.yaml"))],
)
def test_every_group_file_writes_out_exactly_the_constructor_arguments(group, name):
    raw = yaml.safe_load((conf_dir() / group / f"{name}.yaml").read_text())
    assert raw.pop("defaults") == ["_schema", "_self_"]
    want = _fields(SCHEMAS[group])
    got = _yaml_keys(raw)
    if group == "model":  # sampler.ego holds only the fields node 0 overrides
        assert isinstance(raw["sampler"]["ego"], (dict, type(None)))
        got["sampler"]["ego"] = want["sampler"]["ego"] = None
    assert got == want
    group_config(group, name)  # and every value has the schema's type


def test_loss_and_optim_groups_are_checked_when_composed_and_when_the_job_starts(tmp_path):
    with pytest.raises(ConfigCompositionException, match="cls_los"):
        compose(["loss.cls_los=focal"], tmp_path)
    with pytest.raises(ConfigCompositionException, match="warmup"):
        compose(["optim.warmup=5"], tmp_path)
    for bad, msg in (
        ("loss.cls_loss=focl", r"loss\.cls_loss='focl': one of \('focal', 'hard_negative'\)"),
        ("loss.p_target=mixed", r"loss\.p_target='mixed'"),
        ("loss.lambda_p=-1", r"loss\.lambda_p=-1.0: a weight must be >= 0"),
        ("optim.scheduler=step", r"optim\.scheduler='step'"),
        ("loss.lambda_o=???", r"loss\.lambda_o: Missing mandatory value.*conf/loss/default"),
    ):
        with pytest.raises(ConfigError, match=msg):
            check_config(compose(["model=tiny", bad], tmp_path))
    with pytest.raises(ValueError, match=r"unknown fields \['zz'\], missing fields \['lr'\]"):
        OptimConfig.of({"zz": 1, "weight_decay": 0.0, "scheduler": "none", "warmup_steps": 0})
    lc = LossConfig.of(group_config("loss", "default"))
    assert (lc.cls_loss, lc.p_target, lc.p_temperature, lc.lambda_depth) == (
        "focal",
        "soft",
        0.5,
        1.0,
    )


def test_the_optimiser_follows_the_optim_group():
    import torch

    w = torch.nn.Parameter(torch.zeros(2))
    cfg = {"optim": group_config("optim", "adam", {"lr": 0.01}), "trainer": {"max_steps": 120}}
    out = make_optimizer(cfg, [w])
    opt, sched = out["optimizer"], out["lr_scheduler"]["scheduler"]
    lrs = []
    for _ in range(120):
        lrs.append(opt.param_groups[0]["lr"])
        opt.step()
        sched.step()
    assert lrs[0] == pytest.approx(0.01 / 20) and lrs[19] == pytest.approx(0.01)
    assert lrs[70] == pytest.approx(0.01 * (0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * 0.5))))
    assert min(lrs) >= 0.05 * 0.01 - 1e-12
    none = make_optimizer({**cfg, "optim": {**cfg["optim"], "scheduler": "none"}}, [w])
    assert isinstance(none, torch.optim.Adam) and none.param_groups[0]["lr"] == 0.01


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
    assert net.sampler.ego is not None and net.sampler.ego.accel_range == [-4.0, 2.0]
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
    exactly what today's files compose, for the cpu, tiny and paper presets, except the
    eval-mode E_s margins, E_r (weight and margin), E_g's dead-end cost and progress reward and
    the predictions' MBR decoding and the actors' eval candidates that the cpu preset turned on
    later, and E_a's node features
    that every preset turned on later: an old run keeps its own (none), so it evaluates as it
    did."""
    old = LEGACY[case]
    assert is_legacy(old["model"])
    overrides = dict(kv.split("=") for kv in case.split())
    name = overrides.get("model", "cpu")
    use_flow = overrides.get("experiment") == "inmp_t"
    want = group_config("model", name, {"bev": {"use_flow": use_flow}})
    if name == "cpu":
        assert (want["drivable_weight"], want["safety"]["eval_d_safe"]) == (60.0, 2.0)
        assert (want["drivable_margin"], want["drivable_lane_width"]) == (0.95, 0.0)
        assert (want["goal"]["dead_end_cost"], want["goal"]["eval_progress_weight"]) == (8.0, 0.1)
        assert want["eval_prediction_mbr"] == 1.0
        assert want["sampler"]["eval_keep_speed_prob"] == 0.5
        unset = {"eval_d_safe": None, "eval_d_lon": None, "eval_d_actors": None}
        want = {
            **want,
            "drivable_weight": 0.0,
            "drivable_margin": 0.0,
            "eval_prediction_mbr": 0.0,
            "safety": {**want["safety"], **unset},
            "goal": {**want["goal"], "dead_end_cost": 0.0, "eval_progress_weight": 0.0},
            # the SDV's prior changed after these configs were written: they keep their own
            # (and follow_route, added later, is absent there: false, the same candidates)
            "sampler": {
                **want["sampler"],
                "ego": {
                    **{k: v for k, v in want["sampler"]["ego"].items() if k != "follow_route"},
                    "accel_range": [-5.0, 3.0],
                },
                "eval_keep_speed_prob": None,
            },
        }
    assert upgrade_model(old["model"]) == want
    planner = overrides.get("planner", "interactive")
    assert upgrade_planner(old["planner"]) == group_config("planner", planner)
    new = upgrade(old)
    assert not is_legacy(new["model"]) and upgrade(new) is new


def test_old_loss_and_optim_blocks_keep_the_old_codes_defaults():
    """Before the loss / optim schemas the code read absent keys with .get(key, default)."""
    old = {
        **LEGACY["experiment=inmp_s"],
        "loss": {"lambda_o": 1.0, "lambda_p": 1.0, "lambda_d": 1.0, "dp": True},
        "optim": {"lr": 1e-3},
    }
    for k in ("lambda_do", "lambda_dp", "lambda_df"):
        old["loss"][k] = 1.0
    new = upgrade(old)
    lc = LossConfig.of(new["loss"])
    assert (lc.cls_loss, lc.p_target, lc.lambda_depth, lc.do, lc.dp) == (
        "hard_negative",
        "hard",
        0.0,
        False,
        True,
    )
    assert OptimConfig.of(new["optim"]) == OptimConfig(1e-3, 0.0, "none", 0)


def test_a_checkpoint_config_of_the_old_layout_builds_the_same_network():
    from inmp.lit.modules import StudentModule, TeacherModule

    old = LEGACY["experiment=inmp_t model=tiny"]
    cfg = {
        **old,
        "seed": 0,
        "loss": group_config("loss", "default", {"do": False, "dp": False, "df": False}),
        "optim": group_config("optim", "adam", {"lr": 1e-4, "scheduler": "none"}),
        "trainer": {"max_steps": 1},
    }
    teacher = TeacherModule(cfg)
    assert teacher.net.use_flow and teacher.cfg["model"]["bev"]["use_flow"] is True
    fresh = TeacherModule({**cfg, **upgrade(cfg)})
    assert teacher.state_dict().keys() == fresh.state_dict().keys()
    assert not StudentModule({**cfg, "model": {**old["model"], "use_flow": False}}).net.use_flow
    with pytest.raises(ValueError, match="model.bev.use_flow=true"):
        TeacherModule({**cfg, "model": {**old["model"], "use_flow": False}})
