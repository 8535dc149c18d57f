"""Baseline planners (paper §4.3): CIL, VTP, the ego-status MLP, and their Lightning module."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from dataclasses import replace

import pytest
import torch

from inmp.jobs.config import group_config
from inmp.lit.baselines import BaselineModule, displacement_loss, padded_frames
from inmp.model.baselines import BaselineConfig, build_baseline, extrapolate_padded_past
from tests.helpers.env import clean_env
from tests.helpers.experiments import experiments
from tests.helpers.fakes import random_batch

IMG, MAP, F, T = (32, 88), (32, 32), 8, 5


def small(name: str) -> BaselineConfig:
    return BaselineConfig(
        name=name,
        backbone="mobilenetv3_small_050",
        feat_dim=16,
        speed_dim=8,
        hidden=32,
        branch_hidden=16,
        future=F,
        num_past=T,
        image_size=IMG,
    )


def job_cfg(name: str, **baseline) -> dict:
    return {
        "baseline": {
            "name": name,
            "backbone": "mobilenetv3_small_050",
            "feat_dim": 16,
            "speed_dim": 8,
            "hidden": 32,
            "branch_hidden": 16,
            "loss": "l1",
            **baseline,
        }
        if name != "ego_mlp"
        else {"name": name, "hidden": 32, "loss": "l1", **baseline},
        "model": {
            "bev": {"image_size": list(IMG), "num_past": T},
            "sampler": {"future": F, "dt": 0.5},
        },
        "optim": group_config("optim", "adam", {"scheduler": "none"}),
        "trainer": {"max_steps": 10},
        "seed": 0,
    }


def net_inputs(b):
    return b.images, b.ego_past, b.ego_speed, b.command


def commanded_batch(B: int = 3, seed: int = 0):
    """A fake batch whose expert turns with the command: follow straight, left +y, right -y."""
    b = random_batch(B, IMG, MAP, T=T, F=F, seed=seed)
    b.command = torch.arange(B) % 3
    t = torch.arange(1, F + 1) * 0.5
    lateral = torch.tensor([0.0, 1.0, -1.0])[b.command]
    b.ego_future[..., 1] = lateral[:, None] * 0.3 * t**2
    b.ego_past[..., 0] = -4.0 * torch.arange(T - 1, -1, -1) * 0.5  # came from behind at 4 m/s
    return b


@pytest.mark.parametrize("name", ["cil", "vtp"])
def test_branch_selected_by_command_equals_that_branch_run_by_hand(name):
    torch.manual_seed(0)
    net = build_baseline(small(name)).eval()
    b = commanded_batch(3)
    with torch.no_grad():
        out = net(*net_inputs(b))
        h = net.embed(b.images, b.ego_past, b.ego_speed)
        by_hand = torch.stack(
            [net.branches.branch(h[i : i + 1], int(k))[0] for i, k in enumerate(b.command)]
        )
        other = net(b.images, b.ego_past, b.ego_speed, (b.command + 1) % 3)
    assert out.shape == (3, F, 2)
    torch.testing.assert_close(out, by_hand)
    assert (out - other).abs().amax(dim=(1, 2)).min() > 1e-4  # every sample changed


def test_ego_mlp_shape_and_command_changes_output():
    torch.manual_seed(0)
    net = build_baseline(small("ego_mlp")).eval()
    b = commanded_batch(3)
    with torch.no_grad():
        out = net(*net_inputs(b))
        other = net(b.images, b.ego_past, b.ego_speed, (b.command + 1) % 3)
    assert out.shape == (3, F, 2)
    assert (out - other).abs().amax(dim=(1, 2)).min() > 1e-4


def test_ego_mlp_reads_the_route_iff_asked_scaled_by_hand():
    torch.manual_seed(0)
    b = commanded_batch(3)  # route [3, 2, 20, 2]: straight ahead and one lane to the left
    moved = b.route.clone()
    moved[:, 1, :, 1] += 3.5
    on = replace(small("ego_mlp"), route=True, route_shape=(2, 20), route_stride=4)
    nets = {r: build_baseline(replace(on, route=r)).eval() for r in (False, True)}
    with torch.no_grad():
        out = {r: net(*net_inputs(b), b.route) for r, net in nets.items()}
        other = {r: net(*net_inputs(b), moved) for r, net in nets.items()}
        feats = nets[True].route_features(b.route)
    torch.testing.assert_close(other[False], out[False], rtol=0, atol=0)
    assert (other[True] - out[True]).abs().amax(dim=(1, 2)).min() > 1e-4
    # points 0, 4, .., 16 of each lane, x / 100 and y / 10 (scale 10): [x, y] * 5 then lane 2
    lane0 = torch.stack([torch.arange(0, 20, 4) * 3.0 / 100.0, torch.zeros(5)], -1)
    lane1 = torch.stack([torch.arange(0, 20, 4) * 3.0 / 100.0, torch.full((5,), 0.35)], -1)
    torch.testing.assert_close(feats, torch.cat([lane0, lane1]).flatten().expand(3, -1))
    assert nets[True].net[0].in_features == nets[False].net[0].in_features + 20
    with pytest.raises(ValueError, match="route_branches / route_points"):
        nets[True](*net_inputs(b), b.route[:, :1])
    with pytest.raises(ValueError, match="Batch.route"):
        nets[True](*net_inputs(b))


def test_the_closed_loops_padded_start_is_extrapolated_back_by_hand():
    # frame_steps of a window 1 s into an episode (r = 5): two copies of step 0, then 0, 5, 10
    meta = [{"frame_steps": [0, 0, 0, 5, 10]}, {"frame_steps": [5, 10, 15, 20, 25]}, {}]
    padded = padded_frames(meta, 3)
    assert padded.tolist() == [2, 0, 0]
    past = torch.zeros(3, 5, 3)
    past[0, :3] = torch.tensor([-10.0, 1.0, 0.5])  # the first real frame, repeated twice
    past[0, 3] = torch.tensor([-5.0, 0.5, 0.2])
    out = extrapolate_padded_past(past, torch.tensor([4.0, 9.0, 9.0]), padded, dt=0.5)
    back = 2.0 * torch.tensor([math.cos(0.5), math.sin(0.5)])  # 0.5 s at 4 m/s along yaw 0.5
    torch.testing.assert_close(
        out[0, 1], torch.tensor([-10.0, 1.0, 0.5]) - torch.cat([back, torch.zeros(1)])
    )
    torch.testing.assert_close(
        out[0, 0], torch.tensor([-10.0, 1.0, 0.5]) - torch.cat([2 * back, torch.zeros(1)])
    )
    torch.testing.assert_close(out[0, 2:], past[0, 2:], rtol=0, atol=0)
    torch.testing.assert_close(out[1:], past[1:], rtol=0, atol=0)


def test_ego_mlp_plans_from_the_extrapolated_past_in_closed_loop():
    module = BaselineModule(job_cfg("ego_mlp")).eval()
    b = commanded_batch(3)
    b.ego_past[:, :2] = b.ego_past[:, 2:3]  # a static start, as the closed loop pads it
    b.meta = [{"frame_steps": [0, 0, 0, 5, 10]}] * 3
    fixed = extrapolate_padded_past(b.ego_past, b.ego_speed, torch.full((3,), 2), module.dt)
    with torch.no_grad():
        want = module.net(b.images, fixed, b.ego_speed, b.command)
        static = module.net(*net_inputs(b))
    torch.testing.assert_close(module.plan(b)["ego_plan"][..., :2], want)
    assert (want - static).abs().max() > 1e-4


def test_displacement_loss_is_the_mean_waypoint_distance():
    xy = torch.zeros(2, 4, 2)
    target = torch.tensor([3.0, 4.0]).expand(2, 4, 2).clone()
    target[1] = 0.0  # half the samples exact
    assert float(displacement_loss(xy, target)) == pytest.approx(2.5, abs=1e-5)


def test_which_pixels_each_network_reads():
    """ego_mlp reads no image; CIL only the front camera at t0; VTP also the past front frames."""
    torch.manual_seed(0)
    b = commanded_batch(2)
    new_images = random_batch(2, IMG, MAP, T=T, F=F, seed=7).images
    past_front_changed = b.images.clone()
    past_front_changed[:, 0, 0] = new_images[:, 0, 0]
    side_cams_changed = b.images.clone()
    side_cams_changed[:, :, 1:] = new_images[:, :, 1:]

    def run(net, images):
        with torch.no_grad():
            return net(images, b.ego_past, b.ego_speed, b.command)

    nets = {n: build_baseline(small(n)).eval() for n in ("cil", "vtp", "ego_mlp")}
    base = {n: run(net, b.images) for n, net in nets.items()}
    torch.testing.assert_close(run(nets["ego_mlp"], new_images), base["ego_mlp"], rtol=0, atol=0)
    assert (run(nets["cil"], new_images) - base["cil"]).abs().max() > 1e-4
    torch.testing.assert_close(run(nets["cil"], past_front_changed), base["cil"], rtol=0, atol=0)
    assert (run(nets["vtp"], past_front_changed) - base["vtp"]).abs().max() > 1e-4
    for n in ("cil", "vtp"):
        torch.testing.assert_close(run(nets[n], side_cams_changed), base[n], rtol=0, atol=0)


@pytest.mark.parametrize("name", ["cil", "vtp", "ego_mlp"])
def test_a_few_steps_overfit_a_fixed_batch(name):
    torch.manual_seed(0)
    module = BaselineModule(job_cfg(name))
    b = commanded_batch(3)
    opt = torch.optim.Adam(module.parameters(), lr=3e-3)
    losses = []
    for _ in range(40):
        loss = module.plan_loss(module(b), b)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    assert losses[-1] < 0.4 * losses[0], losses[::8]


def test_ego_mlp_with_route_takes_its_shape_from_the_data_and_overfits():
    cfg = {**job_cfg("ego_mlp", route=True, loss="l2"), "data": {"window": {"route_branches": 2}}}
    module = BaselineModule(cfg)
    assert module.bcfg.route_shape == (2, 20)  # route_points: WindowConfig's default
    torch.manual_seed(0)
    b = commanded_batch(3)
    opt = torch.optim.Adam(module.parameters(), lr=3e-3)
    first = float(module.plan_loss(module(b), b).detach())
    for _ in range(40):
        loss = module.plan_loss(module(b), b)
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert float(loss.detach()) < 0.4 * first


def test_plan_returns_waypoints_with_headings_between_them():
    torch.manual_seed(0)
    module = BaselineModule(job_cfg("cil")).eval()
    b = commanded_batch(3)
    plan = module.plan(b)["ego_plan"]
    assert plan.shape == (3, F, 3)
    xy = module(b).detach()
    torch.testing.assert_close(plan[..., :2], xy)
    prev = torch.cat([torch.zeros(3, 1, 2), xy[:, :-1]], 1)
    for i in range(3):
        for f in range(F):
            dx, dy = (xy[i, f] - prev[i, f]).tolist()
            assert math.isclose(float(plan[i, f, 2]), math.atan2(dy, dx), abs_tol=1e-5)


def test_bad_configs_name_the_key():
    with pytest.raises(ValueError, match="baseline.name='nope'"):
        build_baseline(replace(small("cil"), name="nope"))
    cfg = job_cfg("cil")
    del cfg["baseline"]["name"]
    with pytest.raises(ValueError, match="baseline.name"):
        BaselineModule(cfg)
    with pytest.raises(ValueError, match="baseline.loss"):
        BaselineModule(job_cfg("cil", loss="l3"))
    wrong = random_batch(1, (64, 176), MAP, T=T, F=F)
    with pytest.raises(ValueError, match="model.bev.image_size"):
        BaselineModule(job_cfg("cil")).plan(wrong)


@pytest.mark.slow
@pytest.mark.parametrize("name", experiments(stage="baseline"))
def test_cli_trains_each_baseline_with_an_l2_min_checkpoint(name, tmp_path_factory):
    root = tmp_path_factory.getbasetemp() / "baselines_cli"  # one data cache for every baseline
    root.mkdir(exist_ok=True)
    env = clean_env(root)
    run = root / name
    args = [
        f"experiment={name}",
        "data=synthetic_tiny",
        "model=tiny",
        "logger=csv",
        "trainer.max_steps=3",
        "trainer.val_check_interval=3",
        "data.batch_size=2",
        "data.num_workers=0",
        "trainer.limit_val_batches=2",
        f"hydra.run.dir={run}",
    ]
    proc = subprocess.run(
        [sys.executable, "-m", "inmp.train", *args],
        env=env,
        cwd=root,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stderr[-4000:]
    rec = json.loads((run / "metrics.json").read_text())
    assert rec["status"] == "completed" and rec["stage"] == "baseline"
    m = rec["metrics"]
    assert math.isfinite(m["val/plan_L2@4.0s"]) and m["val/plan_L2@4.0s"] > 0.0
    assert 0.0 <= m["val/plan_collision_rate"] <= 1.0 and m["val/loss"] == m["val/L_plan"]
    ckpt_cfg = rec["config"]["callbacks"]["checkpoint"]
    assert ckpt_cfg["monitor"] == "val/plan_L2@4.0s" and ckpt_cfg["mode"] == "min"
    best = list((run / "checkpoints").glob("best-*.ckpt"))
    assert len(best) == 1
    module = BaselineModule.load_from_checkpoint(best[0], map_location="cpu").eval()
    assert module.cfg["baseline"]["name"] == name
    plan = module.plan(random_batch(2, IMG, MAP, T=T, F=F))["ego_plan"]
    assert plan.shape == (2, F, 3) and bool(torch.isfinite(plan).all())


def test_plan_loss_skips_samples_without_an_expert_future():
    torch.manual_seed(0)
    module = BaselineModule(job_cfg("ego_mlp"))
    b = commanded_batch(3)
    xy = module(b)
    b.ego_future_valid = torch.tensor([True, False, True])
    moved = replace(b, ego_future=b.ego_future.clone())
    moved.ego_future[1] += 5.0  # the masked sample's future changes nothing
    torch.testing.assert_close(module.plan_loss(xy, b), module.plan_loss(xy, moved))
    keep = replace(b, ego_future_valid=None)
    ref = module.loss_fn(xy[[0, 2]], b.ego_future[[0, 2], :, :2])
    torch.testing.assert_close(module.plan_loss(xy, b), ref)
    assert not torch.allclose(module.plan_loss(xy, keep), module.plan_loss(xy, moved))
    none = replace(b, ego_future_valid=torch.zeros(3, dtype=torch.bool))
    assert float(module.plan_loss(xy, none)) == 0.0
