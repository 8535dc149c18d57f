"""Paired comparison statistics (inmp.metrics.paired) and the paired record of two arms."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from inmp.closed_loop.compare import check_same_episodes, closed_loop_metrics, paired_result
from inmp.closed_loop.modes import output_suffix
from inmp.metrics import MetricInputError, mcnemar_exact, paired_bootstrap_diff, wilson_interval
from inmp.report.paired import load_episodes, main, pair_episodes


def test_mcnemar_exact_p_values_by_hand():
    # b = 7 A-only episodes, c = 0: p = 2 * P(X <= 0) = 2 * 0.5 ** 7
    a, b = [1] * 7 + [1, 0, 0], [0] * 7 + [1, 0, 0]
    r = mcnemar_exact(a, b)
    assert (r["b"], r["c"], r["both"], r["neither"], r["n"], r["discordant"]) == (7, 0, 1, 2, 10, 7)
    assert r["p_value"] == pytest.approx(0.015625, abs=1e-15)
    # b = 2, c = 10: p = 2 * (C(12,0) + C(12,1) + C(12,2)) / 2**12 = 2 * 79 / 4096
    r = mcnemar_exact([1, 1] + [0] * 10, [0, 0] + [1] * 10)
    assert (r["b"], r["c"]) == (2, 10)
    assert r["p_value"] == pytest.approx(158 / 4096, abs=1e-15)
    # symmetric in the direction of the difference, and capped at 1 (b = c)
    assert mcnemar_exact([0, 0] + [1] * 10, [1, 1] + [0] * 10)["p_value"] == pytest.approx(
        158 / 4096
    )
    assert mcnemar_exact([1, 0], [0, 1])["p_value"] == 1.0
    assert mcnemar_exact([1, 1, 0], [1, 1, 0])["p_value"] == 1.0  # no discordant episode
    # huge n: 0.5 ** 2000 underflows a float, the exact integer tail does not
    assert mcnemar_exact([1] * 1000 + [0] * 1000, [0] * 1000 + [1] * 1000)[
        "p_value"
    ] == pytest.approx(1.0)
    assert mcnemar_exact([1] * 1100, [0] * 1100)["p_value"] == 0.0


def test_paired_bootstrap_on_cases_with_a_known_answer():
    v = [1, 0, 1, 1, 0, 0, 1]
    assert paired_bootstrap_diff(v, v, n_boot=500, seed=3) == (0.0, 0.0, 0.0)
    assert paired_bootstrap_diff([1] * 6, [0] * 6) == (1.0, 1.0, 1.0)
    # half of the episodes A-only, half both: diff 0.5, and the interval straddles it
    a, b = [1] * 20, [0] * 10 + [1] * 10
    d, lo, hi = paired_bootstrap_diff(a, b, n_boot=4000, seed=0)
    assert d == 0.5 and 0.25 < lo < 0.5 < hi < 0.75
    # normal approximation of the resampled mean of d in {0, 1}: sd = sqrt(.25 / 20) = 0.112
    assert hi - lo == pytest.approx(2 * 1.96 * math.sqrt(0.25 / 20), abs=0.04)
    # fixed seed -> the same interval
    assert paired_bootstrap_diff(a, b, 4000, 0) == (d, lo, hi)


def test_pairing_matters_the_bootstrap_resamples_episodes_jointly():
    """Identical outcomes on every episode: the paired interval is exactly 0 even though each
    rate alone is uncertain (an unpaired bootstrap would give a wide interval)."""
    rng = np.random.default_rng(0)
    v = rng.integers(0, 2, 30)
    assert paired_bootstrap_diff(v, v.copy(), n_boot=2000) == (0.0, 0.0, 0.0)
    lo, hi = wilson_interval(int(v.sum()), 30)
    assert hi - lo > 0.3


def test_wilson_interval_by_hand():
    # k = 5, n = 10: centre 0.5, half = 1.96 sqrt(0.025 + 1.96^2 / 400) / (1 + 1.96^2 / 10)
    half = 1.96 * math.sqrt(0.025 + 1.96**2 / 400) / (1 + 1.96**2 / 10)
    assert half == pytest.approx(0.263410, abs=1e-6)
    lo, hi = wilson_interval(5, 10)
    assert (lo, hi) == (pytest.approx(0.5 - half, abs=1e-12), pytest.approx(0.5 + half, abs=1e-12))
    # k = 0: lo = 0, hi = 2 * (z^2 / 2n) / (1 + z^2 / n) = 3.8416 / 13.8416
    assert wilson_interval(0, 10) == (0.0, pytest.approx(3.8416 / 13.8416, abs=1e-12))
    lo, hi = wilson_interval(10, 10)
    assert hi == 1.0 and lo == pytest.approx(1 - 3.8416 / 13.8416, abs=1e-12)
    assert wilson_interval(5, 10, z=0.0) == (0.5, 0.5)


def test_bad_inputs_are_one_clear_error():
    with pytest.raises(MetricInputError, match="same length"):
        mcnemar_exact([1, 0], [1])
    with pytest.raises(MetricInputError, match="same length >= 1"):
        paired_bootstrap_diff([], [])
    with pytest.raises(MetricInputError, match="binary outcomes"):
        mcnemar_exact([0.5, 1], [1, 1])
    with pytest.raises(MetricInputError, match="NaN"):
        paired_bootstrap_diff([math.nan], [1.0])
    with pytest.raises(MetricInputError, match="0 < level < 1"):
        paired_bootstrap_diff([1], [0], level=1.5)
    with pytest.raises(MetricInputError, match="0 <= k <= n"):
        wilson_interval(3, 2)


def _episode(seed: int, success: bool, collision: bool = False) -> dict:
    return {
        "seed": seed,
        "success": success,
        "collision": collision,
        "offroad": False,
        "timeout": not (success or collision),
        "on_route_time": 1.0,
        "drive_time": 2.0,
        "plan_times": [0.01],
        "net_times": [0.005],
        "flow_times": [],
        "world": {"scenario": "merge"},
    }


def test_paired_result_counts_and_checks_the_seeds():
    seeds = [5, 6, 7, 8]
    a = [_episode(s, ok) for s, ok in zip(seeds, [True, True, True, False])]
    b = [
        _episode(s, ok, col)
        for s, ok, col in zip(seeds, [True, False, False, False], [False, True, False, False])
    ]
    r = paired_result({"interactive": a, "non_interactive": b}, seeds, n_boot=200, seed=1)
    assert (r["A"], r["B"], r["seeds"]) == ("interactive", "non_interactive", seeds)
    assert r["success_A"] == [1, 1, 1, 0] and r["success_B"] == [1, 0, 0, 0]
    assert (r["b"], r["c"], r["both"], r["neither"]) == (2, 0, 1, 1)
    assert r["p_value"] == pytest.approx(0.5) and r["SR_diff"] == pytest.approx(0.5)
    assert (r["SR_A"], r["SR_B"], r["collision_rate_B"]) == (0.75, 0.25, 0.25)
    assert r["SR_diff_lo"] <= 0.5 <= r["SR_diff_hi"] and r["n_boot"] == 200
    with pytest.raises(AssertionError, match="arm non_interactive drove seeds \\[5, 6, 8, 7\\]"):
        paired_result({"interactive": a, "non_interactive": [b[0], b[1], b[3], b[2]]}, seeds)
    other_world = [dict(e, world={"scenario": "highway"}) for e in b]
    with pytest.raises(AssertionError, match="other world configs"):
        check_same_episodes({"interactive": a, "non_interactive": other_world}, seeds)


def test_closed_loop_metrics_carry_the_wilson_interval_of_sr():
    m = closed_loop_metrics([_episode(s, s < 5) for s in range(10)])
    assert m["SR"] == 0.5 and m["episodes"] == 10
    assert (m["SR_lo"], m["SR_hi"]) == pytest.approx(wilson_interval(5, 10))


def test_output_suffix_keeps_every_mode_apart():
    names = {
        (p, m, c): f"eval{output_suffix(p, m, c)}.json"
        for p in ("learned", "gt", "tracked")
        for m in (None, "interactive", "non_interactive")
        for c in (False, True)
        if not (m and c)
    }
    assert names[("learned", None, False)] == "eval.json"
    assert names[("gt", None, False)] == "eval_gt.json"
    assert names[("learned", "non_interactive", False)] == "eval_non_interactive.json"
    assert names[("gt", None, True)] == "eval_gt_paired.json"
    assert names[("tracked", "interactive", False)] == "eval_tracked_interactive.json"
    assert len(set(names.values())) == len(names)
    with pytest.raises(
        ValueError, match=r"perception='lidar' must be one of \('learned', 'gt', 'tracked'\)"
    ):
        output_suffix("lidar")
    with pytest.raises(ValueError, match="planner_mode='fni' must be null"):
        output_suffix("learned", "fni")


def _record(path, episodes, status="completed", **extra):
    rec = {
        "status": status,
        "error": None,
        "ckpt": "w.ckpt",
        "perception": "learned",
        "planner_mode": "interactive",
        "config": {"inference": {"progress_weight": 0.1}},
        "episodes": episodes,
        **extra,
    }
    path.write_text(json.dumps(rec))
    return str(path)


def test_two_records_pair_by_world_and_seed_whatever_their_order(tmp_path, capsys):
    # A: seeds 0-5 succeed except 4, 5; B (other order, two files): only 0, 1 and 5 succeed
    a_ok = {0: True, 1: True, 2: True, 3: True, 4: False, 5: False}
    b_ok = {0: True, 1: True, 2: False, 3: False, 4: False, 5: True}
    a = _record(tmp_path / "a.json", [_episode(s, a_ok[s]) for s in range(6)])
    b1 = _record(tmp_path / "b1.json", [_episode(s, b_ok[s]) for s in (5, 3, 1)])
    b2 = _record(tmp_path / "b2.json", [_episode(s, b_ok[s], s == 2) for s in (4, 2, 0)])
    res = main([a, f"{b1},{b2}", "--labels", "wp01", "wp005", "--json", str(tmp_path / "o")])
    p = res["paired"]
    assert p["seeds"] == list(range(6)) and p["success_B"] == [1, 1, 0, 0, 0, 1]
    # only A: seeds 2, 3; only B: seed 5 -> p = 2 (C(3,0) + C(3,1)) / 8 = 1
    assert (p["b"], p["c"], p["both"], p["neither"]) == (2, 1, 2, 1)
    assert p["p_value"] == pytest.approx(1.0) and p["SR_diff"] == pytest.approx(1 / 6)
    assert res["arms"]["wp01"]["SR"] == pytest.approx(4 / 6)
    assert res["arms"]["wp005"]["collision_rate"] == pytest.approx(1 / 6)
    out = capsys.readouterr().out
    assert "only wp01 2, only wp005 1" in out and "p = 1.0000" in out
    assert json.loads((tmp_path / "o").read_text())["paired"]["b"] == 2
    # the same seed in another world is another episode
    hw = [dict(_episode(s, True), world={"scenario": "highway"}) for s in range(6)]
    res = pair_episodes([_episode(s, a_ok[s]) for s in range(6)] + hw, hw, common=True)
    assert res["n_left_out"] == {"A": 6, "B": 0} and res["paired"]["both"] == 6


def test_pairing_two_records_refuses_what_it_cannot_pair(tmp_path):
    eps = [_episode(s, True) for s in range(4)]
    with pytest.raises(ValueError, match="1 only in A .* --common"):
        pair_episodes(eps, eps[:3])
    assert pair_episodes(eps, eps[:3], common=True)["paired"]["n"] == 3
    with pytest.raises(ValueError, match="share no episode"):
        pair_episodes(eps[:2], eps[2:], common=True)
    with pytest.raises(ValueError, match="side B holds seed 1 .* twice"):
        pair_episodes(eps, eps + eps[1:2])
    failed = _record(tmp_path / "f.json", [], status="failed", error="boom")
    with pytest.raises(ValueError, match="status 'failed' \\(boom\\)"):
        load_episodes([failed])
    paired = _record(tmp_path / "p.json", eps, arms={"interactive": {}})
    with pytest.raises(ValueError, match="already a paired record"):
        load_episodes([paired])
    with pytest.raises(ValueError, match="not a readable"):
        load_episodes([tmp_path / "missing.json"])
    with pytest.raises(SystemExit):
        main([paired, paired])
