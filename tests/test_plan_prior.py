"""The plan-prior prototype (benchmarks/bench_plan_prior.py) reads what its training saw.

Its torch features of a batch must equal the ceiling benchmark's numpy window features, which
the prior was fitted on; a mismatch would silently evaluate a different prior.
"""

from __future__ import annotations

import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).parents[1] / "benchmarks"))
import bench_plan_ceiling as ceiling  # noqa: E402
import bench_plan_prior as prior  # noqa: E402
from inmp.core.grid import BevGrid  # noqa: E402
from inmp.data.windows import WindowConfig, window_geometry  # noqa: E402

SYNTHETIC = {"worlds": [{"scenario": "merge", "route_lanes": True}], "weathers": ["clear_day"]}


def test_batch_features_equal_the_window_features_the_prior_was_fitted_on():
    ep, coop = ceiling.rollout((SYNTHETIC, 3))
    ego, agents, target = ceiling.window_features(ep, coop)
    assert len(ego) > 5 and agents.shape[1:] == (ceiling.AGENTS, 15)
    cfg = WindowConfig(max_agents=ceiling.AGENTS, route_points=40, route_spacing=3.0)
    grid = BevGrid(-80.0, 80.0, -80.0, 80.0, 1.0)
    # the first window's t0 is 2 Hz frame 4 = 10 Hz step 20; window w sits 5 steps later
    for w in (0, len(ego) // 2, len(ego) - 1):
        g = window_geometry(ep, 20 + 5 * w, cfg, grid)
        batch = SimpleNamespace(
            ego_past=torch.tensor(g["ego_past"][None], dtype=torch.float32),
            ego_speed=torch.tensor([float(g["ego_speed"])]),
            route=torch.tensor(g["route"][None], dtype=torch.float32),
            command=torch.tensor([int(g["command"])]),
            meta=[{}],
            batch_size=1,
        )
        np.testing.assert_allclose(prior.ego_features(batch)[0].numpy(), ego[w], atol=1e-5)
        np.testing.assert_allclose(target[w], g["ego_future"][:, :2], atol=1e-5)


def test_node_features_match_the_nodes_arm_slots():
    state = torch.tensor([[[5.0, 2.0, 0.1, 10.0], [-20.0, 4.0, 0.0, 20.0], [0.0, 0.0, 0.0, 0.0]]])
    valid, cls = torch.tensor([[True, True, False]]), torch.tensor([[1, 2, 0]])
    f = prior.node_features(state, valid, cls).view(ceiling.AGENTS, 15)
    np.testing.assert_allclose(
        f[0, :6],
        [5 / 32, 2 / 32, np.cos(0.1), np.sin(0.1), np.cos(0.1) / 2, np.sin(0.1) / 2],
        rtol=1e-6,
    )
    assert f[0, 12] == 1 and f[1, 12] == 0 and f[0, ceiling.VALID] == 1
    assert f[2:].abs().sum() == 0


def test_trust_region_choice_matches_a_loop_over_candidates():
    g = torch.Generator().manual_seed(0)
    B, K, trust, eps = 64, 16, 1.5, 0.05
    cost = torch.rand(B, K, generator=g) * 4
    d = torch.rand(B, K, generator=g) * 10
    safe = (torch.rand(B, K, generator=g) - 0.5).clamp_min(0)
    argmin = cost.argmin(-1)
    keep = torch.rand(B, generator=g) < 0.25
    for s, e in ((None, None), (safe, eps)):
        got = prior.trust_region_choice(cost, d, argmin, trust, keep, s, e)
        for b in range(B):
            if keep[b]:
                assert got[b] == argmin[b]
                continue
            ok = [
                k
                for k in range(K)
                if cost[b, k] <= cost[b].min() + trust
                and (s is None or s[b, k] <= s[b, argmin[b]] + e)
            ]
            assert got[b] == min(ok, key=lambda k: float(d[b, k]))
    # the argmin itself always qualifies, so a zero trust region returns it
    zero = prior.trust_region_choice(cost, d, argmin, 0.0, torch.zeros(B, dtype=torch.bool))
    assert torch.equal(zero, argmin)
    # and an unbounded one the candidate nearest tau_hat
    wide = prior.trust_region_choice(cost, d, argmin, 1e9, torch.zeros(B, dtype=torch.bool))
    assert torch.equal(wide, d.argmin(-1))
