"""BEV tracking over closed-loop replans (inmp.closed_loop.tracking, perception=tracked)."""

import numpy as np
import pytest
import torch

from inmp import PEDESTRIAN, VEHICLE
from inmp.closed_loop.episodes import drive
from inmp.closed_loop.policies import NetworkPolicy
from inmp.closed_loop.tracking import BevTracker, BevTrackerConfig, ego_to_world, world_to_ego
from inmp.world.sim import World, WorldConfig
from tests.helpers.tiny_model import DATA, WORLD, tiny_student


def _car(x: float, vx: float = 10.0) -> np.ndarray:
    return np.array([[x, 0.0, 1.9, 4.6, 0.0, vx, 0.0]])


def test_a_track_is_confirmed_coasts_and_dies():
    tr = BevTracker(
        BevTrackerConfig(
            birth_score=0.1, confirm_score=0.5, confirm_hits=2, max_coast=2, vel_gain=0.0
        )
    )
    car = np.array([VEHICLE])
    assert tr.update(_car(0.0), np.array([0.2]), car, t=0.0).tolist() == []  # tentative
    keep = tr.update(_car(5.2), np.array([0.2]), car, t=0.5)  # 0.5 s at 10 m/s: 5 m, matched
    assert keep.tolist() == [0] and tr.hits[0] == 2 and tr.boxes[0, 0] == pytest.approx(5.2)
    for t, x in ((1.0, 10.2), (1.5, 15.2)):  # missed twice: coasts at constant velocity
        keep = tr.update(np.zeros((0, 7)), np.zeros(0), np.zeros(0, np.int64), t=t)
        assert keep.tolist() == [0] and tr.boxes[0, 0] == pytest.approx(x)
    tr.update(np.zeros((0, 7)), np.zeros(0), np.zeros(0, np.int64), t=2.0)  # third miss
    assert len(tr.boxes) == 0
    # a tentative track that is missed once is gone; a confident detection is confirmed at once
    tr.update(_car(0.0), np.array([0.2]), car, t=3.0)
    tr.update(np.zeros((0, 7)), np.zeros(0), np.zeros(0, np.int64), t=3.5)
    assert len(tr.boxes) == 0
    assert tr.update(_car(0.0), np.array([0.9]), car, t=4.0).tolist() == [0]


def test_a_tracks_velocity_is_filtered_from_its_displacement():
    """The detector says 16 m/s, the car moves at 12 m/s: v_k = 12 + 4 * (1 - g)^k."""
    car = np.array([VEHICLE])
    for gain in (0.0, 0.5, 1.0):
        tr = BevTracker(BevTrackerConfig(birth_score=0.0, confirm_score=0.0, vel_gain=gain))
        for k in range(4):
            tr.update(_car(6.0 * k, vx=16.0), np.array([0.9]), car, t=0.5 * k)
            assert tr.boxes[0, 5] == pytest.approx(12 + 4 * (1 - gain) ** k)
        assert tr.boxes[0, 6] == pytest.approx(0.0) and tr.hits[0] == 4
    # a stopped car the detector sees at 13 m/s: predicted 6.5 m away, yet matched to its last
    # centre, so one track whose velocity decays to 0
    tr = BevTracker(BevTrackerConfig(birth_score=0.0, confirm_score=0.0, vel_gain=0.5))
    for k in range(4):
        tr.update(_car(20.0, vx=13.0), np.array([0.9]), car, t=0.5 * k)
    assert len(tr.boxes) == 1 and tr.hits[0] == 4
    assert tr.boxes[0, 5] == pytest.approx(13.0 * 0.5**3)
    # a phantom at the last centre of a moving track does not steal its detection
    tr = BevTracker(BevTrackerConfig(birth_score=0.0, confirm_score=0.0, vel_gain=0.5))
    tr.update(_car(0.0, vx=12.0), np.array([0.9]), car, t=0.0)
    both = np.concatenate([_car(0.3, vx=12.0), _car(6.0, vx=12.0)])
    tr.update(both, np.array([0.9, 0.9]), np.array([VEHICLE, VEHICLE]), t=0.5)
    assert tr.hits.tolist() == [2, 1] and tr.boxes[:, 0].tolist() == [6.0, 0.3]
    assert tr.boxes[0, 5] == pytest.approx(12.0)
    # after a coasted replan the displacement spans both intervals (1 s)
    tr = BevTracker(BevTrackerConfig(birth_score=0.0, confirm_score=0.0, vel_gain=1.0))
    tr.update(_car(0.0, vx=12.0), np.array([0.9]), car, t=0.0)
    tr.update(np.zeros((0, 7)), np.zeros(0), np.zeros(0, np.int64), t=0.5)
    tr.update(_car(11.0, vx=20.0), np.array([0.9]), car, t=1.0)
    assert tr.boxes[0, 5] == pytest.approx(11.0) and tr.misses[0] == 0
    with pytest.raises(ValueError, match="vel_gain"):
        BevTrackerConfig(vel_gain=1.5)


def test_matching_is_nearest_first_same_class_and_gated():
    tr = BevTracker(BevTrackerConfig(birth_score=0.0, confirm_score=0.0, match_dist=2.5))
    boxes = np.concatenate([_car(0.0, 0.0), _car(10.0, 0.0)])
    tr.update(boxes, np.array([0.9, 0.9]), np.array([VEHICLE, VEHICLE]), t=0.0)
    # the detections arrive in the other order, one of them as a pedestrian: the car at 10 m
    # matches its track, the "pedestrian" at 0 m does not (another class) and is born anew
    moved = np.concatenate([_car(10.5, 0.0), _car(0.4, 0.0)])
    tr.update(moved, np.array([0.9, 0.9]), np.array([VEHICLE, PEDESTRIAN]), t=0.5)
    # track 0 (the car at 0 m) missed and coasting, track 1 matched, the pedestrian new
    assert tr.hits.tolist() == [1, 2, 1] and tr.misses.tolist() == [1, 0, 0]
    assert sorted(tr.boxes[:, 0].tolist()) == pytest.approx([0.0, 0.4, 10.5])
    far = BevTracker(BevTrackerConfig(birth_score=0.0, confirm_score=0.0, match_dist=2.5))
    far.update(_car(0.0, 0.0), np.array([0.9]), np.array([VEHICLE]), t=0.0)
    far.update(_car(3.0, 0.0), np.array([0.9]), np.array([VEHICLE]), t=0.5)
    assert far.hits.tolist() == [1, 1]  # 3 m > match_dist: a new track


def test_frames_round_trip():
    rng = np.random.default_rng(0)
    boxes = rng.normal(0, 5, (20, 7))
    pose = np.array([100.0, -3.0, 0.4])
    back = world_to_ego(ego_to_world(boxes, pose), pose)
    np.testing.assert_allclose(back[:, [0, 1, 2, 3, 5, 6]], boxes[:, [0, 1, 2, 3, 5, 6]], atol=1e-9)
    np.testing.assert_allclose(np.cos(back[:, 4] - boxes[:, 4]), 1.0, atol=1e-9)
    w = ego_to_world(np.array([[1.0, 0.0, 2.0, 4.0, 0.0, 1.0, 0.0]]), pose)
    np.testing.assert_allclose(w[0, [0, 1, 4]], [100 + np.cos(0.4), -3 + np.sin(0.4), 0.4])
    np.testing.assert_allclose(w[0, 5:7], [np.cos(0.4), np.sin(0.4)])  # velocity rotated only


def test_tracked_plans_as_learned_with_a_pass_through_tracker():
    from tests.helpers.fakes import random_batch

    module = tiny_student()
    module.net.set_inference(score_thresh=0.0)  # untrained scores are low: keep every box
    cfg = module.cfg["model"]
    batch = random_batch(1, cfg["bev"]["image_size"], (32, 32))
    learned = module.plan(batch, perception="learned")

    def same(d):
        return d

    same.birth_score = 0.0
    tracked = module.plan(batch, perception="tracked", tracker=same)
    assert bool(learned["valid"].any())
    for key in ("ego_plan", "boxes", "actor_boxes", "predictions"):
        torch.testing.assert_close(tracked[key], learned[key])
    with pytest.raises(ValueError, match="needs a tracker"):
        module.plan(batch, perception="tracked")


def test_a_tracked_policy_drives_and_plans_against_its_tracks():
    module = tiny_student()
    module.net.set_inference(score_thresh=0.0)
    cfg = BevTrackerConfig(birth_score=0.0, confirm_score=0.0)
    policy = NetworkPolicy(module, DATA, perception="tracked", tracking=cfg)
    rec = drive(World(WorldConfig.from_dict(WORLD), 11), policy, max_steps=12)
    assert rec["perception"] == "tracked" and rec["steps"] == 12
    out = policy.last["out"]
    n = int(out["valid"].sum())
    assert n == len(policy.mot.boxes) > 0  # every track is confirmed at confirm_score 0
    want = world_to_ego(policy.mot.boxes, policy.last["pose"])
    np.testing.assert_allclose(out["boxes"][:n].double().numpy(), want, atol=1e-4)
