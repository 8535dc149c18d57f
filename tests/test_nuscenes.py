"""nuScenes path: the generated fixture through the real devkit, and NuScenesDataset's Samples."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

pytest.importorskip("nuscenes")

from inmp import PEDESTRIAN, VEHICLE  # noqa: E402
from inmp.core.grid import BevGrid  # noqa: E402
from inmp.core.sample import CAMERA_NAMES, COMMANDS, ContractError, collate  # noqa: E402
from inmp.data import nuscenes_fixture as fx  # noqa: E402
from inmp.data.nuscenes import NuScenesDataset, category_to_class, load_nuscenes  # noqa: E402
from inmp.data.nuscenes_map import load_nuscenes_map  # noqa: E402

OFFSET = 1.5  # NuScenesDataset's default ego_centre_offset (rear axle -> centre)
KW = dict(version="v1.0-mini", image_size=(48, 80), max_agents=8)


@pytest.fixture(scope="module")
def root(tmp_path_factory) -> Path:
    return fx.make_nuscenes_fixture(tmp_path_factory.mktemp("nusc"), n_scenes=2, n_samples=16)


@pytest.fixture(scope="module")
def train(root) -> NuScenesDataset:
    return NuScenesDataset(root, split="train", **KW)


def _copy(root: Path, dst: Path) -> Path:
    shutil.copytree(root, dst)
    return dst


def test_fixture_loads_in_the_devkit(root):
    nusc = load_nuscenes(str(root), "v1.0-mini")
    assert [s["name"] for s in nusc.scene] == ["scene-0061", "scene-0103"]
    assert len(nusc.sample) == 32
    first = nusc.sample[0]
    assert set(first["data"]) == {*CAMERA_NAMES, "LIDAR_TOP"}
    assert Path(nusc.get_sample_data_path(first["data"]["CAM_FRONT"])).is_file()
    lead = [nusc.get("sample_annotation", a) for a in first["anns"]]
    assert {a["category_name"] for a in lead} >= {"vehicle.car", "human.pedestrian.adult"}
    nmap = load_nuscenes_map(str(root), fx.LOCATION)
    x, y = fx.road_to_world(0, 10.0, 0.0)
    on = nmap.layers_on_point(float(x), float(y))
    assert on["drivable_area"] and on["lane"] and not on["walkway"]
    assert nmap.get_closest_lane(float(x), float(y)) == fx.token("lane", 0, 0)


def test_windows_skip_scene_edges(train):
    # 16 keyframes, 4 before t0 and 8 after: t0 = keyframes 4..7 of the one train scene
    assert len(train) == 4
    nusc = train.nusc
    for i in range(4):
        s = train[i]
        assert s.meta["episode"] == "scene-0061"
        assert s.meta["t0"] == fx.token("sample", 0, 4 + i)
    assert (
        nusc.get("sample", train.windows[0][0])["prev"] == ""
    )  # the first window starts at keyframe 0


def test_sample_shapes_and_collate(train):
    s = train[0]
    assert s.images.shape == (5, 6, 3, 48, 80) and s.images.dtype == torch.uint8
    assert s.hd_map.shape == (4, 200, 200)
    assert s.agent_boxes.shape == (8, 7) and s.agent_future.shape == (8, 8, 3)
    assert s.flow is None
    b = collate([train[0], train[1]]).validate()
    assert b.batch_size == 2


def test_lead_car_ten_metres_ahead(train):
    """The lead car is LEAD_GAP m ahead of the ego pose (rear axle) in global coordinates."""
    for i in (0, 3):
        s = train[i]
        k = _row(s, VEHICLE, x=fx.LEAD_GAP - OFFSET, y=0.0)
        assert torch.allclose(
            s.agent_boxes[k, :2], torch.tensor([fx.LEAD_GAP - OFFSET, 0.0]), atol=1e-3
        )
        np.testing.assert_allclose(
            s.agent_boxes[k, 2:5].numpy(), [1.9, 4.6, fx.LEAD_YAW], atol=1e-5
        )
        # moving with the ego at 5 m/s along x (devkit's centred difference of its global track)
        np.testing.assert_allclose(s.agent_boxes[k, 5:].numpy(), [5.0, 0.0], atol=1e-4)
        assert s.agent_past_valid[k].all() and s.agent_future_valid[k].all()
        lead_x = (
            fx.LEAD_GAP - OFFSET + 2.5 * np.arange(1, 9)
        )  # keeps its gap to the ego (5 m/s, 0.5 s steps)
        np.testing.assert_allclose(s.agent_future[k, :, 0].numpy(), lead_x, atol=1e-4)


def test_no_centre_offset_puts_the_lead_car_at_ten(root):
    ds = NuScenesDataset(root, split="train", ego_centre_offset=0.0, **KW)
    s = ds[0]
    k = _row(s, VEHICLE, x=fx.LEAD_GAP, y=0.0)
    np.testing.assert_allclose(s.agent_boxes[k, :2].numpy(), [fx.LEAD_GAP, 0.0], atol=1e-3)
    # cam_to_ego is then the calibrated_sensor record itself (CAM_FRONT of the fixture's rig)
    np.testing.assert_allclose(s.cam_to_ego[0, :3, 3].numpy(), [1.6, 0.0, 1.5], atol=1e-5)
    assert torch.allclose(
        ds[0].cam_to_ego[:, :3, 3] - torch.tensor([OFFSET, 0, 0]),
        NuScenesDataset(root, split="train", **KW)[0].cam_to_ego[:, :3, 3],
        atol=1e-5,
    )


def test_classes_pedestrian_parked_and_dropped(train):
    s = train[0]  # t0 = keyframe 4, the ego 10 m along the road
    assert category_to_class("human.pedestrian.adult") == PEDESTRIAN
    assert category_to_class("human.pedestrian.stroller") == 0
    assert category_to_class("vehicle.bus.rigid") == VEHICLE
    assert category_to_class("movable_object.barrier") == 0
    k = _row(s, PEDESTRIAN, x=25.0 - 10.0 - OFFSET, y=-8.0 + 1.2 * 2.0)
    assert s.agent_cls[k] == 2
    np.testing.assert_allclose(
        s.agent_boxes[k, [4, 5, 6]].numpy(), [np.pi / 2, 0.0, 1.2], atol=1e-4
    )
    # lead, truck, pedestrian, parked car; not the stroller, the barrier or the car 120 m ahead
    assert int(s.agent_valid.sum()) == 4
    assert sorted(s.agent_cls[s.agent_valid].tolist()) == [1, 1, 1, 2]
    assert (s.agent_cls[~s.agent_valid] == 0).all() and (s.agent_boxes[~s.agent_valid] == 0).all()


def test_agent_valid_masks_where_the_track_ends(train):
    # the parked car is annotated at keyframes 3..9 only
    s = train[0]  # window keyframes 0..12, t0 = 4
    k = _row(s, VEHICLE, x=30.0 - 10.0 - OFFSET, y=4.5)
    assert s.agent_past_valid[k].tolist() == [False, False, False, True, True]
    assert s.agent_future_valid[k].tolist() == [True] * 5 + [False] * 3
    assert (s.agent_past[k, :3] == 0).all() and (s.agent_future[k, 5:] == 0).all()
    # parked: at the same place of the t0 frame at every annotated step, facing against the road
    np.testing.assert_allclose(
        s.agent_future[k, :5, :2].numpy(), [[30.0 - 10.0 - OFFSET, 4.5]] * 5, atol=1e-4
    )
    assert np.allclose(np.cos(s.agent_future[k, :5, 2].numpy()), -1.0, atol=1e-6)


def test_ego_trajectory_speed_route_command(train, tmp_path):
    s = train[1]
    np.testing.assert_allclose(s.ego_past[:, 0].numpy(), [-10.0, -7.5, -5.0, -2.5, 0.0], atol=1e-4)
    np.testing.assert_allclose(s.ego_future[:, 0].numpy(), 2.5 * np.arange(1, 9), atol=1e-4)
    np.testing.assert_allclose(s.ego_past_poses[0, :3, 3].numpy(), [-10.0, 0.0, 0.0], atol=1e-4)
    assert torch.equal(s.ego_past_poses[-1], torch.eye(4))
    assert abs(float(s.ego_speed) - 5.0) < 1e-4
    assert s.route.shape == (3, 20, 2)  # the path, repeated to route_branches
    np.testing.assert_allclose(s.route[0, :, 0].numpy(), 3.0 * np.arange(20), atol=1e-4)
    assert COMMANDS[int(s.command)] == "follow"
    turning = fx.make_nuscenes_fixture(tmp_path / "turn", n_samples=13, ego_yaw_rate=0.15)
    t = NuScenesDataset(turning, split="train", **KW)[0]
    # an arc of radius r = 5 / 0.15 m turning 0.6 rad in 4 s; the centre is OFFSET ahead of the axle
    assert (
        abs(float(t.ego_future[-1, 1]) - (5 / 0.15 * (1 - np.cos(0.6)) + OFFSET * np.sin(0.6)))
        < 1e-3
    )
    assert COMMANDS[int(t.command)] == "left"


def test_intrinsics_rescaled(train):
    s = train[0]
    f = 80 / 2 / np.tan(np.deg2rad(70) / 2)  # the fixture's 70 deg FOV front camera, at W = 80
    np.testing.assert_allclose(
        s.intrinsics[0].numpy(), [[f, 0, 40], [0, f * 48 / 90 * 160 / 80, 24], [0, 0, 1]], rtol=1e-5
    )


def test_map_raster_matches_the_fixture_road(train):
    s = train[0]  # ego centre at along = 10 + OFFSET on the road's centre line, heading along it
    g = BevGrid()
    m = s.hd_map.numpy()

    def cell(x, y):
        i, j = g.to_index(np.array(x), np.array(y))
        return int(i), int(j)

    drivable, lines, junction, walkway = m
    # road: lateral in [ROAD_RIGHT, ROAD_LEFT] = [-2, 6] (y left), any x outside the cross street
    for y, want in ((5.2, 1), (6.8, 0), (-1.2, 1), (-2.8, 0), (20.0, 0)):
        assert drivable[cell(0.0, y)] == want, y
    # the cross street is drivable far to the side, and it is the junction
    x_cross = 50.0 - 10.0 - OFFSET
    assert drivable[cell(x_cross, 20.0)] == 1 and junction[cell(x_cross, 20.0)] == 1
    assert junction[cell(0.0, 0.0)] == 0
    assert (
        junction[cell(40.0 - 10.0 - OFFSET + 0.6, 0.0)] == 1
        and junction[cell(40.0 - 10.0 - OFFSET - 0.6, 0.0)] == 0
    )
    assert walkway[cell(0.0, 8.5)] == 1 and walkway[cell(0.0, 5.0)] == 0
    # the divider at y = 2 lies on a cell border: one of the two cells beside it is drawn
    assert max(lines[cell(0.0, 1.75)], lines[cell(0.0, 2.25)]) == 1
    assert (
        lines[cell(0.0, 1.0)] == 0
        and lines[cell(0.0, 3.0)] == 0
        and lines[:, 80:120].sum() <= 2 * 200
    )
    # by area, in the 20 m band |y| < 10: the 8 m road over 80 m of x, plus the 20 m cross street;
    # cv2 fills the cells a border touches too, so at most one extra cell line per border
    exact = 8 / 20 * (1 - 20 / 100) + 20 / 100
    assert exact <= drivable[:, 80:120].mean() <= exact + (2 * 200 + 2 * 40) / (200 * 40)


def test_val_split_and_unknown_split(root):
    val = NuScenesDataset(root, split="val", **KW)
    assert {val[i].meta["episode"] for i in range(len(val))} == {"scene-0103"}
    assert len(NuScenesDataset(root, split="val", splits={"test": "val"}, **KW)) == len(val)
    with pytest.raises(ValueError, match="not a nuScenes split.*mini_train"):
        NuScenesDataset(root, split="trainn", **KW)


def test_missing_dataroot_and_table(root, tmp_path):
    with pytest.raises(FileNotFoundError, match=r"nope.*v1\.0-mini/.*samples/.*maps/"):
        NuScenesDataset(tmp_path / "nope", split="train", **KW)
    broken = _copy(root, tmp_path / "broken")
    (broken / "v1.0-mini" / "ego_pose.json").unlink()
    with pytest.raises(FileNotFoundError, match=r"ego_pose\.json"):
        NuScenesDataset(broken, split="train", **KW)


def test_missing_camera_is_a_contract_error(root, tmp_path):
    broken = _copy(root, tmp_path / "nocam")
    path = broken / "v1.0-mini" / "sample_data.json"
    sd = json.loads(path.read_text())
    gone = fx.token("sd", 0, "CAM_BACK_LEFT", 5)
    path.write_text(json.dumps([r for r in sd if r["token"] != gone]))
    with pytest.raises(ContractError, match=f"{fx.token('sample', 0, 5)}.*CAM_BACK_LEFT"):
        NuScenesDataset(broken, split="train", **KW)


def test_flow_is_the_sliding_texture(root):
    pytest.importorskip("inmp.data.flow")
    val = NuScenesDataset(root, split="val", flow=True, **KW)
    s = val[1].validate()  # keyframes 1..5: frame 0 has the keyframe before it
    assert s.flow.shape == (5, 6, 2, 48, 80)
    # the fixture's crops slide 4 px (at W = 160) per keyframe: I_t(u) = I_{t-1}(u + 4 * 80/160)
    u = s.flow[:, :, 0, 8:-8, 8:-30]
    assert abs(float(u.median()) - 2.0) < 0.3
    assert (
        float(val[0].flow[0].abs().max()) == 0.0
    )  # keyframe 0 starts the scene: no previous frame


def test_detection_eval_runs_on_the_fixture(root, tmp_path):
    """GT boxes written as a results JSON give AP 1 for car and pedestrian in the devkit's eval."""
    from nuscenes.eval.common.config import config_factory
    from nuscenes.eval.detection.evaluate import DetectionEval
    from nuscenes.eval.detection.utils import category_to_detection_name

    nusc = load_nuscenes(str(root), "v1.0-mini")
    scene = next(s["token"] for s in nusc.scene if s["name"] == "scene-0061")
    results = {}
    for s in nusc.sample:
        if s["scene_token"] == scene:
            recs = [nusc.get("sample_annotation", a) for a in s["anns"]]
            results[s["token"]] = [
                {
                    "sample_token": s["token"],
                    "translation": r["translation"],
                    "size": r["size"],
                    "rotation": r["rotation"],
                    "velocity": [0.0, 0.0],
                    "detection_name": name,
                    "detection_score": 0.5,
                    "attribute_name": "",
                }
                for r in recs
                if (name := category_to_detection_name(r["category_name"]))
            ]
    meta = {
        "use_camera": True,
        "use_lidar": False,
        "use_radar": False,
        "use_map": False,
        "use_external": False,
    }
    (tmp_path / "results.json").write_text(json.dumps({"meta": meta, "results": results}))
    ev = DetectionEval(
        nusc,
        config_factory("detection_cvpr_2019"),
        str(tmp_path / "results.json"),
        "mini_train",
        str(tmp_path / "eval"),
        verbose=False,
    )
    aps = ev.evaluate()[0].serialize()["mean_dist_aps"]
    assert aps["car"] > 0.999 and aps["pedestrian"] > 0.999 and aps["bus"] == 0.0


def test_hydra_config_builds_the_datamodule(root, monkeypatch):
    hydra = pytest.importorskip("hydra")
    from hydra import compose, initialize_config_dir

    monkeypatch.setenv("NUSCENES_ROOT", str(root))
    conf = Path(__file__).resolve().parents[1] / "conf" / "data"
    with initialize_config_dir(str(conf), version_base="1.3"):
        cfg = compose(
            "nuscenes",
            overrides=[
                "nuscenes.version=v1.0-mini",
                "image_size=[48,80]",
                "window.max_agents=8",
                # the data group alone: what it takes from the model group (image size, grid,
                # past frames, future steps) is given here
                "window.past=5",
                "window.future=8",
                "grid={x_min:-24.0,x_max:24.0,y_min:-24.0,y_max:24.0,res:1.5}",
                "batch_size=2",
                "num_workers=0",
            ],
        )
    dm = hydra.utils.instantiate(cfg)
    dm.setup("fit")
    batch = next(iter(dm.val_dataloader())).validate()
    assert batch.images.shape == (2, 5, 6, 3, 48, 80) and batch.agent_boxes.shape == (2, 8, 7)
    assert batch.meta[0]["episode"] == "scene-0103"


def _row(s, cls: int, x: float, y: float) -> int:
    """Index of the valid agent of class ``cls`` nearest (x, y), asserting it is within 0.1 m."""
    d = torch.linalg.norm(s.agent_boxes[:, :2] - torch.tensor([x, y]), dim=1)
    d[~s.agent_valid | (s.agent_cls != cls)] = float("inf")
    k = int(torch.argmin(d))
    assert float(d[k]) < 0.1, (s.agent_boxes, x, y)
    return k
