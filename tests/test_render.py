"""Camera rig, camera renderer and HD-map raster of the embedded world (inmp.core.rig /
render / hdmap), against analytic projections and hand-computed grid cells."""

from __future__ import annotations

import numpy as np
import pytest

import inmp
from inmp.core.grid import BevGrid
from inmp.core.rig import CameraRig
from inmp.core.sample import CAMERA_NAMES
from inmp.world.hdmap import MAP_CHANNELS, render_hdmap
from inmp.world.render import WEATHERS, render_cameras
from inmp.world.types import LINE_DASHED, LINE_NONE, LINE_SOLID, Lane, RoadGeometry

EGO = np.array([0.0, 0.0, 0.0, 20.0, 0.0])


def make_road() -> RoadGeometry:
    """Straight 2-lane main road along +x (lanes at y = 3.5 and 0) and a ramp on the right
    that becomes a merge lane at y = -3.5 for x in [50, 160]."""
    x = np.array([-150.0, 400.0])
    main0 = Lane(np.stack([x, [3.5, 3.5]], 1), 3.5, LINE_SOLID, LINE_DASHED, "main", "main/0")
    main1 = Lane(np.stack([x, [0.0, 0.0]], 1), 3.5, LINE_DASHED, LINE_SOLID, "main", "main/1")
    rx = np.linspace(-150.0, 50.0, 21)
    ramp = Lane(
        np.stack([rx, -3.5 - 16.5 * (1 - np.cos(np.pi * (50 - rx) / 200)) / 2], 1),
        3.5,
        LINE_SOLID,
        LINE_SOLID,
        "ramp",
        "ramp/0",
    )
    merge = Lane(
        np.array([[50.0, -3.5], [160.0, -3.5]]), 3.5, LINE_DASHED, LINE_SOLID, "merge", "ramp/1"
    )
    merge_area = np.array([[50.0, -5.25], [160.0, -5.25], [160.0, -1.75], [50.0, -1.75]])
    walk = np.array([[-150.0, 6.5], [400.0, 6.5], [400.0, 9.0], [-150.0, 9.0]])
    return RoadGeometry([main0, main1, ramp, merge], [merge_area], [walk])


def make_agents(rows: list[tuple]) -> dict:
    """Agents dict as World.agents() from rows (cls, x, y, yaw, (r, g, b)[, (l, w, h)]); ego
    prepended. Default sizes: cars 4.5 x 1.9 x 1.6 m, pedestrians 0.5 x 0.5 x 1.75 m."""
    rows = [(inmp.VEHICLE, *EGO[:3], (255, 255, 255))] + rows
    size = [
        r[5] if len(r) > 5 else (4.5, 1.9, 1.6) if r[0] == inmp.VEHICLE else (0.5, 0.5, 1.75)
        for r in rows
    ]
    return {
        "ids": np.arange(len(rows), dtype=np.int64),
        "cls": np.array([r[0] for r in rows], np.int64),
        "states": np.array([(r[1], r[2], r[3], 0.0, 0.0) for r in rows], np.float64),
        "size": np.array(size, np.float32),
        "color": np.array([r[4] for r in rows], np.uint8),
    }


def render(
    rows: list[tuple], weather: str = "clear_day", rig: CameraRig | None = None
) -> np.ndarray:
    return render_cameras(
        make_road(), make_agents(rows), EGO, rig or CameraRig.nuscenes_like(), weather
    )


def expected_pixel(
    point: np.ndarray, yaw_deg: float, cam_xy: tuple, f: float, c: tuple
) -> tuple[float, float, float]:
    """Analytic (u, v, depth) of an ego-frame point in a level camera looking along yaw."""
    yaw = np.deg2rad(yaw_deg)
    d = np.asarray(point, float) - np.array([cam_xy[0], cam_xy[1], 1.5])
    x = d[0] * np.sin(yaw) - d[1] * np.cos(yaw)  # right
    y = -d[2]  # down
    z = d[0] * np.cos(yaw) + d[1] * np.sin(yaw)  # forward
    return c[0] + f * x / z, c[1] + f * y / z, z


def test_projection_of_known_points_matches_the_mounts():
    rig = CameraRig.nuscenes_like(128, 352)
    assert rig.names == CAMERA_NAMES
    uv, depth = rig.project(np.array([[10.0, 0.0, 1.5], [0.0, 10.0, 1.5]]))
    f70 = 176 / np.tan(np.deg2rad(35))
    np.testing.assert_allclose(rig.intrinsics[0], [[f70, 0, 176], [0, f70, 64], [0, 0, 1]])
    np.testing.assert_allclose(uv[0, 0], [176.0, 64.0], atol=1e-9)  # image centre
    assert depth[0, 0] == pytest.approx(10.0 - 1.6)
    vis = rig.visible(np.array([[10.0, 0.0, 1.5], [0.0, 10.0, 1.5]]))
    assert vis[:, 0].tolist() == [True, False, False, False, False, False]
    # (0, 10) is 98 deg from the front-left camera (FOV 20..90 deg) and 84 deg from the
    # back-left one (75..145 deg).
    assert vis[:, 1].tolist() == [False, False, False, False, True, False]
    u, v, z = expected_pixel([0.0, 10.0, 1.5], 110.0, (-0.9, 0.6), f70, (176.0, 64.0))
    np.testing.assert_allclose(uv[4, 1], [u, v], atol=1e-9)
    assert depth[4, 1] == pytest.approx(z)
    # A point below the horizon, off-axis, in the front-right camera.
    p = np.array([8.0, -6.0, 0.5])
    u, v, z = expected_pixel(p, -55.0, (1.4, -0.5), f70, (176.0, 64.0))
    np.testing.assert_allclose(rig.project(p[None])[0][2, 0], [u, v], atol=1e-9)
    assert 0 < u < 352 and 64 < v < 128


def test_cam_to_ego_is_a_rigid_opencv_mount():
    rig = CameraRig.nuscenes_like()
    r = rig.cam_to_ego[:, :3, :3]
    np.testing.assert_allclose(
        r @ np.transpose(r, (0, 2, 1)), np.tile(np.eye(3), (6, 1, 1)), atol=1e-12
    )
    np.testing.assert_allclose(np.linalg.det(r), 1.0)
    np.testing.assert_allclose(r[0][:, 2], [1, 0, 0], atol=1e-12)  # optical axis = ego +x
    np.testing.assert_allclose(r[0][:, 0], [0, -1, 0], atol=1e-12)  # image right = ego -y
    np.testing.assert_allclose(r[:, :, 1], np.tile([0, 0, -1.0], (6, 1)), atol=1e-12)  # down
    np.testing.assert_allclose(rig.cam_to_ego[:, 2, 3], 1.5)
    yaws = np.rad2deg(np.arctan2(r[:, 1, 2], r[:, 0, 2]))
    np.testing.assert_allclose(yaws, [0, 55, -55, 180, 110, -110], atol=1e-9)
    np.testing.assert_allclose(
        rig.ego_to_cam() @ rig.cam_to_ego, np.tile(np.eye(4), (6, 1, 1)), atol=1e-12
    )
    back_fov = 2 * np.rad2deg(np.arctan(176 / rig.intrinsics[3, 0, 0]))
    assert back_fov == pytest.approx(110.0)
    half = rig.rescaled(64, 176)
    np.testing.assert_allclose(half.intrinsics[:, :2], rig.intrinsics[:, :2] / 2)
    np.testing.assert_allclose(half.intrinsics[:, 2], np.tile([0, 0, 1.0], (6, 1)))


def single_lane(left: int = LINE_NONE, right: int = LINE_SOLID) -> RoadGeometry:
    lane = Lane(np.array([[-100.0, 3.5], [100.0, 3.5]]), 3.5, left, right, "main", "main/0")
    return RoadGeometry([lane])


def test_hdmap_lane_lands_on_hand_computed_cells():
    grid = BevGrid()  # 0.5 m, cell j centre at y = -50 + (j + 0.5) * 0.5
    m = render_hdmap(single_lane(), EGO, grid)
    assert m.shape == (4, 200, 200) and m.dtype == np.float32 and MAP_CHANNELS[0] == "drivable"
    assert set(np.unique(m)) <= {0.0, 1.0}
    # Lane covers y in [1.75, 5.25]: cell centres j = 103 .. 110 lie on its edges.
    assert (m[0][:, 104:110] == 1).all()
    assert (m[0][:, :102] == 0).all() and (m[0][:, 112:] == 0).all()
    # Right border (solid) at y = 1.75 = centre of column 103, drawn one cell wide.
    assert (m[1][:, 103] == 1).all()
    assert m[1][:, :102].sum() == 0 and m[1][:, 105:].sum() == 0
    assert m[2].sum() == 0 and m[3].sum() == 0
    # Ego at (100, 0) facing world +y: the lane lies 3.5 m ahead, across the grid, and world
    # -x is to the ego's left; the lane ends at world x = 100 = ego y 0, so only y > 0 is road.
    turned = render_hdmap(single_lane(), np.array([100.0, 0.0, np.pi / 2, 0, 0]), grid)
    assert (turned[0][104:110, 101:] == 1).all()
    assert (
        turned[0][:102].sum() == 0 and turned[0][112:].sum() == 0 and turned[0][:, :99].sum() == 0
    )


def test_hdmap_dashes_merge_area_and_sidewalk():
    grid = BevGrid()
    m = render_hdmap(make_road(), np.array([100.0, 0.0, 0.0, 0, 0]), grid)
    dashed = m[1][:, 103]  # the dashed border between the main lanes, y = 1.75
    assert 0.25 < dashed.mean() < 0.5  # dash 3 m every 9 m, plus line caps
    # Merge area: x in [50, 160], y in [-5.25, -1.75] -> rows of x - 100 in [-50, 50) all,
    # columns j = 90 .. 96 inside.
    assert (m[2][:, 91:96] == 1).all() and m[2][:, 98:].sum() == 0
    # Sidewalk: y in [6.5, 9] -> columns 113 .. 117.
    assert (m[3][:, 114:117] == 1).all() and m[3][:, :112].sum() == 0 and m[3][:, 119:].sum() == 0


def centre_pixel(rig: CameraRig, cam: int, point: tuple) -> tuple[int, int]:
    uv, depth = rig.project(np.array([point], float))
    assert depth[cam, 0] > 0
    return int(uv[cam, 0, 1]), int(uv[cam, 0, 0])  # (row, col)


def test_vehicle_ahead_shows_its_colour_in_front_only():
    rig = CameraRig.nuscenes_like()
    empty = render([])
    red = render([(inmp.VEHICLE, 12.0, 0.0, 0.0, (220, 20, 20))])
    # Centre of the body part (z 0.2..0.58 of 1.6 m) of the rear face at x = 12 - 2.25.
    r, c = centre_pixel(rig, 0, (9.75, 0.0, 0.6))
    pix = red[0, r, c].astype(int)
    assert pix[0] > pix[1] + 60 and pix[0] > pix[2] + 60, pix
    assert not np.array_equal(empty[0, r, c], red[0, r, c])
    for cam in (3, 4, 5):  # back cameras cannot see it
        np.testing.assert_array_equal(red[cam], empty[cam])
    changed = np.abs(red[0].astype(int) - empty[0]).sum(-1) > 0
    rows, cols = np.nonzero(changed)
    # The car is centred in the image: its pixels are symmetric about the centre column.
    assert abs((cols.min() + cols.max()) / 2 - 176) <= 2


def test_near_car_occludes_far_car_regardless_of_agent_order():
    rig = CameraRig.nuscenes_like()
    near = (inmp.VEHICLE, 10.0, 0.0, 0.0, (20, 20, 220), (8.0, 2.5, 3.0))  # a bus: one tall box
    far = (inmp.VEHICLE, 25.0, 0.3, 0.0, (220, 20, 20))
    r, c = centre_pixel(rig, 0, (22.75, 0.3, 0.6))  # rear face of the far car
    alone = render([far])[0, r, c].astype(int)
    assert alone[0] > alone[2] + 60, alone  # the far car alone covers that pixel
    for rows in ([near, far], [far, near]):
        pix = render(rows)[0, r, c].astype(int)
        assert pix[2] > pix[0] + 60, pix  # blue (near) wins


def test_ground_polygons_behind_the_camera_are_clipped_not_lost():
    img = render([])
    for cam in (0, 3):  # the road passes under the front and back cameras
        pix = img[cam, -3, 176].astype(int)
        assert np.ptp(pix) < 15 and pix.mean() < 120, pix  # grey asphalt, not green grass
    # One 4-vertex quad from 50 m behind to 50 m ahead: only near-plane clipping keeps it.
    quad = np.array([[-50.0, -2.0], [50.0, -2.0], [50.0, 2.0], [-50.0, 2.0]])
    walk = render_cameras(
        RoadGeometry([], sidewalks=[quad]), make_agents([]), EGO, CameraRig.nuscenes_like()
    )
    for cam in (0, 3):
        pix = walk[cam, -3, 176].astype(int)
        assert np.ptp(pix) < 30 and pix.mean() > 120, pix  # light sidewalk grey
    no_road = render_cameras(RoadGeometry([]), make_agents([]), EGO, CameraRig.nuscenes_like())
    grass = no_road[0, -3, 176].astype(int)
    assert grass[1] > grass[0] + 10 and grass[1] > grass[2] + 10, grass
    sky = img[0, 2, 176].astype(int)
    assert sky[2] > sky[0] + 40  # blue sky above the horizon


def test_clip_near_cuts_a_polygon_at_the_plane():
    from inmp.world.render_geom import clip_near

    square = np.array([[-1.0, 0, -1], [1, 0, -1], [1, 0, 1], [-1, 0, 1]])  # z from -1 to 1
    out = clip_near(square, 0.5)
    np.testing.assert_allclose(out, [[1, 0, 0.5], [1, 0, 1], [-1, 0, 1], [-1, 0, 0.5]])
    assert clip_near(square - [0, 0, 5], 0.1) is None
    ahead = square + [0, 0, 5]
    assert clip_near(ahead, 0.1) is ahead


def test_weather_variants_differ_and_unknown_raises():
    rows = [
        (inmp.VEHICLE, 15.0, 3.5, 0.0, (200, 200, 30)),
        (inmp.PEDESTRIAN, 12.0, 7.5, 1.0, (40, 150, 60)),
    ]
    imgs = {w: render(rows, w).astype(int) for w in WEATHERS}
    assert set(WEATHERS) == {"clear_day", "rain_day", "clear_sunset", "rain_sunset"}
    names = list(imgs)
    for a in range(len(names)):
        for b in range(a + 1, len(names)):
            assert np.abs(imgs[names[a]] - imgs[names[b]]).mean() > 5, (names[a], names[b])
    # Sunset skies are warmer (red over blue at the horizon) than day skies.
    horizon = 64 - 3
    assert (
        imgs["clear_sunset"][0, horizon, :, 0].mean()
        > imgs["clear_sunset"][0, horizon, :, 2].mean()
    )
    assert imgs["clear_day"][0, horizon, :, 2].mean() > imgs["clear_day"][0, horizon, :, 0].mean()
    # Rain lowers contrast.
    assert imgs["rain_day"].std() < imgs["clear_day"].std()
    with pytest.raises(ValueError, match="clear_day, rain_day, clear_sunset, rain_sunset"):
        render(rows, "snow")
    # Noise only with a generator, deterministic for a seed.
    road, agents, rig = make_road(), make_agents(rows), CameraRig.nuscenes_like()
    n1 = render_cameras(road, agents, EGO, rig, "rain_day", np.random.default_rng(1))
    n2 = render_cameras(road, agents, EGO, rig, "rain_day", np.random.default_rng(1))
    np.testing.assert_array_equal(n1, n2)
    assert not np.array_equal(n1, render_cameras(road, agents, EGO, rig, "rain_day"))


def test_shapes_for_other_resolutions_and_grids():
    rig = CameraRig.nuscenes_like().rescaled(64, 176)
    rows = [(inmp.VEHICLE, 12.0, 0.0, 0.0, (220, 20, 20))]
    img = render(rows, rig=rig)
    assert img.shape == (6, 64, 176, 3) and img.dtype == np.uint8
    # Same scene at half resolution: the car's centre pixel is red-dominant there as well.
    r, c = centre_pixel(rig, 0, (9.75, 0.0, 0.6))
    assert img[0, r, c, 0] > img[0, r, c, 1] + 60
    big = CameraRig.nuscenes_like(256, 704)
    assert render(rows, rig=big).shape == (6, 256, 704, 3)
    grid = BevGrid(x_min=-20.0, x_max=40.0, y_min=-10.0, y_max=10.0, res=0.25)
    m = render_hdmap(make_road(), EGO, grid)
    assert m.shape == (4, 240, 80) and m.dtype == np.float32
    # Lane main/0 (y in [1.75, 5.25]) -> columns (y + 10) / 0.25 in [47, 61).
    assert (m[0][:, 48:60] == 1).all()


def test_agents_validity_and_range():
    rows = [(inmp.VEHICLE, 12.0, 0.0, 0.0, (220, 20, 20))]
    agents = make_agents(rows)
    agents["valid"] = np.array([True, False])
    rig = CameraRig.nuscenes_like()
    hidden = render_cameras(make_road(), agents, EGO, rig)
    np.testing.assert_array_equal(hidden, render([]))
    with pytest.raises(ValueError, match="states"):
        render_cameras(make_road(), {**agents, "states": np.zeros(3)}, EGO, rig)


def test_preview_map_is_forward_up_left_left(tmp_path):
    from inmp.world.preview import CLASS_COLOURS, EGO_COLOUR, camera_mosaic, map_image

    rig, grid = CameraRig.nuscenes_like(), BevGrid()
    agents = make_agents(
        [(inmp.VEHICLE, 20.0, 0.0, 0.0, (9, 9, 9)), (inmp.VEHICLE, 0.0, 20.0, 0.0, (9, 9, 9))]
    )
    bev = map_image(render_hdmap(make_road(), EGO, grid), grid, agents, EGO, None, rig)
    assert bev.shape == (200, 200, 3)
    # Display row = X - 1 - i, column = Y - 1 - j. Rear halves (x - 1 m), away from the black
    # heading ticks: x = 19 -> i = 138 -> row 61; y = 20 -> j = 140 -> col 59.
    assert tuple(bev[61, 99]) == CLASS_COLOURS[inmp.VEHICLE]  # ahead = up
    assert tuple(bev[101, 59]) == CLASS_COLOURS[inmp.VEHICLE]  # left = left
    assert tuple(bev[101, 99]) == EGO_COLOUR
    assert tuple(bev[138, 99]) != CLASS_COLOURS[inmp.VEHICLE]  # nothing behind
    images = np.arange(6, dtype=np.uint8)[:, None, None, None] * np.ones((6, 128, 352, 3), np.uint8)
    mosaic = camera_mosaic(images, rig.names)
    assert mosaic.shape == (2 * (128 + 16), 3 * 352, 3)
    # nuScenes layout: FL F FR over BL B BR (camera index = pixel value).
    assert [mosaic[100, 100 + 352 * k, 0] for k in range(3)] == [1, 0, 2]
    assert [mosaic[250, 100 + 352 * k, 0] for k in range(3)] == [4, 3, 5]


def test_preview_cli_writes_png_from_the_simulator(tmp_path):
    import cv2

    from inmp.world.preview import main

    out = main(
        ["--out", str(tmp_path / "p.png"), "--seed", "0", "--steps", "2", "--weather", "rain_day"]
    )
    img = cv2.imread(str(out))
    assert img is not None and img.shape == (2 * (128 + 16), 3 * 352 + 2 * (128 + 16) - 16, 3)
