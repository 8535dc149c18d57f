"""Data drivers (``inmp.world.expert.DRIVERS``) and ``data.synthetic.extra_train``: episodes
whose SDV goes where the expert never does, which train every term except the SDV's L_P."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from inmp.core.sample import ContractError, Sample, collate
from inmp.data.datamodule import generation_config
from inmp.data.store import config_key
from inmp.data.synthetic import generate_episode
from inmp.world.expert import DRIVERS, CloseDriver, ExpertDriver
from inmp.world.rollout import run_episode
from inmp.world.sim import World, WorldConfig
from tests.helpers.fake_episodes import make_dm
from tests.helpers.fakes import random_batch
from tests.helpers.tiny_model import tiny_student

EXTRA = {"driver": "close", "seeds": [500, 1]}


def _synthetic(**over) -> dict:
    return {
        "worlds": [{"scenario": "fake"}],
        "weathers": ["clear_day"],
        "codec": "png",
        "splits": {"train": [0, 2], "val": [10_000, 1], "test": [20_000, 1]},
        **over,
    }


def _min_lead_gap(ep) -> float:
    """The smallest centre distance to a car ahead in the SDV's lane (|dy| < 1.5 m, its frame)."""
    best = np.inf
    for t in range(ep.num_steps):
        e = ep.states[t, 0]
        c, s = np.cos(e[2]), np.sin(e[2])
        m = ep.valid[t].copy()
        m[0] = False
        d = ep.states[t, m, :2] - e[:2]
        lon, lat = d[:, 0] * c + d[:, 1] * s, -d[:, 0] * s + d[:, 1] * c
        ahead = lon[(lon > 0) & (np.abs(lat) < 1.5)]
        if len(ahead):
            best = min(best, float(ahead.min()))
    return best


def test_close_driver_tailgates_where_the_expert_keeps_its_distance():
    cfg = WorldConfig(scenario="merge")
    expert = run_episode(cfg, 40000)
    close = run_episode(cfg, 40000, CloseDriver)
    assert expert.info["collision"] is False and close.info["collision"] is False
    assert _min_lead_gap(expert) > 12.0  # 13.0 m: the expert's headway
    assert _min_lead_gap(close) < 7.5  # 7.0 m between centres: 2.5 m bumper to bumper


def test_lateral_offset_follows_the_lane_that_far_left():
    world = World(WorldConfig(scenario="highway", lanes=3, target_lane=2, vehicles=0), 3)
    driver = ExpertDriver(world, lateral_offset=1.0)
    path = world.layout.paths[world.layout.plan[0]]
    d = []
    for k in range(80):
        world.step(*driver.act())
        if k >= 40:  # settled
            d.append(float(path.project(world.ego_state()[None, :2])[1][0]))
    assert np.mean(d) == pytest.approx(1.0, abs=0.25)
    assert np.std(d) < 0.2


def test_drivers_registry_and_unknown_driver():
    assert DRIVERS["expert"] is ExpertDriver and DRIVERS["close"] is CloseDriver
    with pytest.raises(ValueError, match="extra_train.driver='bogus'"):
        generate_episode({"worlds": [{}], "weathers": ["clear_day"], "driver": "bogus"}, 0)


def test_extra_train_episodes_train_without_an_ego_target(tmp_path):
    base = make_dm(tmp_path / "a", synthetic=_synthetic())
    dm = make_dm(tmp_path / "b", synthetic=_synthetic(extra_train=EXTRA))
    # the expert's store keeps its key; the data driver's episodes are a store of their own
    assert config_key(dm.episode_store().gen_cfg) == config_key(base.episode_store().gen_cfg)
    assert dm.episode_store("close").gen_cfg == {**dm.episode_store().gen_cfg, "driver": "close"}
    assert "driver" not in generation_config([16, 40], {}, {})
    dm.prepare_data()
    dm.setup("fit")
    assert len(dm.datasets["train"]) == 18 + 9 and len(dm.datasets["val"]) == 9
    labels = [(s.meta["episode"], bool(s.ego_future_valid)) for s in dm.datasets["train"]]
    assert {e: ok for e, ok in labels} == {0: True, 1: True, 500: False}
    assert all(bool(s.ego_future_valid) for s in dm.datasets["val"])
    b = collate([dm.datasets["train"][i] for i in (0, 20)])
    assert b.ego_future_valid.tolist() == [True, False]
    b.validate()


def test_extra_train_bad_config(tmp_path):
    with pytest.raises(ValueError, match="overlap the val split"):
        make_dm(tmp_path, synthetic=_synthetic(extra_train={"driver": "close", "seeds": [9999, 3]}))
    with pytest.raises(ValueError, match="extra_train="):
        make_dm(tmp_path, synthetic=_synthetic(extra_train={"driver": "close"}))
    with pytest.raises(ValueError, match="extra_train.driver='clos'"):
        make_dm(tmp_path, synthetic=_synthetic(extra_train={"driver": "clos", "seeds": [500, 1]}))


def test_collate_needs_ego_future_valid_on_all_or_none():
    batch = random_batch(1, (16, 40), (32, 32))
    fields = {f.name: getattr(batch, f.name) for f in dataclasses.fields(Sample)}
    a = Sample(**{k: v[0] if isinstance(v, torch.Tensor) else v for k, v in fields.items()})
    a.meta = {}
    b = dataclasses.replace(a, ego_future_valid=torch.tensor(False))
    with pytest.raises(ContractError, match="ego_future_valid"):
        collate([a, b])
    assert collate([a, a]).ego_future_valid is None


def test_masked_ego_future_is_no_l_p_target():
    module = tiny_student()
    batch = random_batch(2, (32, 88), (32, 32), N=8)
    other = dataclasses.replace(batch, ego_future=batch.ego_future + 3.0)

    def l_p(b, ok):
        b = dataclasses.replace(b, ego_future_valid=torch.tensor(ok))
        nodes = module.net.gt_nodes(b)
        assert nodes.gt_valid[:, 0].tolist() == ok
        with torch.no_grad():
            return module.loss_terms(b, 0)["L_P"]

    torch.testing.assert_close(l_p(batch, [False, False]), l_p(other, [False, False]))
    assert not torch.allclose(l_p(batch, [True, True]), l_p(other, [True, True]))
    assert module.net.gt_nodes(batch).gt_valid[:, 0].all()  # None: the SDV's future is a target
