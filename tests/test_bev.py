"""BEV feature map F_b (paper §3.1): lift-splat, pillar pooling, index cache, warping, encoder."""

from __future__ import annotations

import math

import numpy as np
import pytest
import timm
import torch

from inmp.core.grid import BevGrid
from inmp.model.backbones import FusedEncoder, WeightsError
from inmp.model.bev import (
    BevEncoder,
    LiftSplat,
    depth_bins,
    points_to_cells,
    splat,
)
from inmp.model.temporal import TemporalFusion, warp_to_t0
from tests.helpers.tiny_model import bev_config

# OpenCV camera (x right, y down, z forward) -> ego (x forward, y left, z up), looking along +x.
R_FRONT = torch.tensor([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


def _rig(yaw: float, t: tuple[float, float, float]) -> torch.Tensor:
    """cam_to_ego [4, 4] of a camera at t, looking along the ego yaw ``yaw`` (level)."""
    c, s = math.cos(yaw), math.sin(yaw)
    rz = torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    m = torch.eye(4)
    m[:3, :3] = rz @ R_FRONT
    m[:3, 3] = torch.tensor(t)
    return m


def _pose(x: float = 0.0, y: float = 0.0, yaw: float = 0.0) -> torch.Tensor:
    c, s = math.cos(yaw), math.sin(yaw)
    m = torch.eye(4)
    m[:2, :2] = torch.tensor([[c, -s], [s, c]])
    m[0, 3], m[1, 3] = x, y
    return m


def test_depth_bins_paper():
    d = depth_bins(4.0, 45.0, 1.0)
    assert len(d) == 41 and d[0] == 4.0 and d[-1] == 44.0


def test_splat_equals_loop_with_dropped_points():
    g = torch.Generator().manual_seed(0)
    grid = BevGrid(-3.0, 3.0, -2.0, 2.0, 1.0)  # X=6, Y=4: axis swaps would show
    pts = (torch.rand(300, 3, generator=g) - 0.5) * torch.tensor([9.0, 6.0, 4.0])
    feats = torch.randn(300, 5, generator=g)
    cells = points_to_cells(pts, grid, (-1.0, 1.0))
    out = splat(feats, cells, grid.nx * grid.ny + 1)[:-1].view(grid.nx, grid.ny, 5)
    ref = torch.zeros(grid.nx, grid.ny, 5)
    dropped = 0
    for p, f in zip(pts.tolist(), feats):
        i, j = math.floor((p[0] + 3.0) / 1.0), math.floor((p[1] + 2.0) / 1.0)
        if 0 <= i < 6 and 0 <= j < 4 and -1.0 <= p[2] < 1.0:
            ref[i, j] += f
        else:
            dropped += 1
    assert 50 < dropped < 250
    torch.testing.assert_close(out, ref, atol=1e-5, rtol=0)


def test_lift_splat_equals_naive_loop():
    """Whole lift (frustum, K^-1, cam_to_ego, eq. 1) + pooling vs a per-point numpy loop."""
    g = torch.Generator().manual_seed(1)
    B, T, C, Cf, H, W, h, w = 2, 2, 2, 3, 16, 24, 2, 3
    grid = BevGrid(-6.0, 6.0, -5.0, 5.0, 1.0)
    bins = depth_bins(2.0, 8.0, 2.0)  # 2, 4, 6
    ls = LiftSplat(grid, (H, W), (h, w), bins, z_bounds=(-1.0, 2.5))
    K = torch.tensor([[20.0, 0.0, 12.0], [0.0, 20.0, 8.0], [0.0, 0.0, 1.0]]).repeat(B, C, 1, 1)
    K[1, :, 0, 0] = 14.0
    c2e = torch.stack(
        [
            torch.stack([_rig(0.3, (1.0, 0.2, 1.5)), _rig(2.5, (-0.5, 0.4, 1.4))]),
            torch.stack([_rig(-1.2, (0.3, -0.6, 1.6)), _rig(math.pi, (-1.0, 0.0, 1.5))]),
        ]
    )
    ctx = torch.randn(B, T, C, Cf, h, w, generator=g)
    logits = torch.randn(B, T, C, len(bins), h, w, generator=g)
    out = ls(ctx, logits, K, c2e)
    assert out.shape == (B, T, Cf, grid.nx, grid.ny)

    pi = logits.softmax(3).numpy().astype(np.float64)
    ref = np.zeros((B, T, Cf, grid.nx, grid.ny))
    kept = total = 0
    for b, t, c, d, r, col in np.ndindex(B, T, C, len(bins), h, w):
        u, v, depth = (col + 0.5) * W / w - 0.5, (r + 0.5) * H / h - 0.5, float(bins[d])
        ray = np.linalg.inv(K[b, c].double().numpy()) @ np.array([u * depth, v * depth, depth])
        m = c2e[b, c].double().numpy()
        x, y, z = m[:3, :3] @ ray + m[:3, 3]
        i, j = math.floor((x + 6.0) / 1.0), math.floor((y + 5.0) / 1.0)
        total += 1
        if 0 <= i < grid.nx and 0 <= j < grid.ny and -1.0 <= z < 2.5:
            ref[b, t, :, i, j] += pi[b, t, c, d, r, col] * ctx[b, t, c, :, r, col].double().numpy()
            kept += 1
    assert 0 < kept < total  # some points fall outside the grid / z slab and are dropped
    np.testing.assert_allclose(out.double().numpy(), ref, atol=1e-5, rtol=0)


def test_point_in_front_of_cam_front_lands_in_expected_cell():
    # 32x88 image, stride 8 -> 4x11 feature cells; cell (row 2, col 6) has centre (u, v) =
    # (6.5*8 - 0.5, 2.5*8 - 0.5) = (51.5, 19.5). With fx = fy = 50, (cx, cy) = (43.5, 15.5), the
    # point at depth 10 m is 8/50*10 = 1.6 m right and 4/50*10 = 0.8 m below the camera (1.5 m
    # high) -> ego (10, -1.6, 0.7). Grid [-15, 15) at 2 m: i = floor(25/2) = 12,
    # j = floor(13.4/2) = 6.
    grid = BevGrid(-15.0, 15.0, -15.0, 15.0, 2.0)
    bins = depth_bins(4.0, 20.0, 2.0)  # 4, 6, ..., 18: 10 m is index 3
    ls = LiftSplat(grid, (32, 88), (4, 11), bins)
    K = torch.tensor([[50.0, 0.0, 43.5], [0.0, 50.0, 15.5], [0.0, 0.0, 1.0]]).view(1, 1, 3, 3)
    c2e = _rig(0.0, (0.0, 0.0, 1.5)).view(1, 1, 4, 4)
    ctx = torch.zeros(1, 1, 1, 2, 4, 11)
    ctx[0, 0, 0, :, 2, 6] = torch.tensor([1.0, 2.0])
    logits = torch.zeros(1, 1, 1, len(bins), 4, 11)
    logits[0, 0, 0, 3, 2, 6] = 60.0  # pi ~ one-hot at 10 m
    out = ls(ctx, logits, K, c2e)[0, 0]
    torch.testing.assert_close(out[:, 12, 6], torch.tensor([1.0, 2.0]))
    out[:, 12, 6] = 0
    assert out.abs().max() < 1e-6


def test_warp_identity_and_translation_sign():
    grid = BevGrid(-8.0, 8.0, -4.0, 4.0, 1.0)  # X=16, Y=8
    maps = torch.randn(2, 3, 16, 8, generator=torch.Generator().manual_seed(2))
    eye = torch.eye(4).repeat(2, 1, 1)
    torch.testing.assert_close(warp_to_t0(maps, eye, grid), maps, atol=1e-5, rtol=0)

    # Ego moved +2 m forward from t to t0, so frame t sits at x = -2 in frame t0: a feature at
    # x = 5.5 (cell 13) in frame t is at x = 3.5 (cell 11) in frame t0.
    out = warp_to_t0(maps, _pose(x=-2.0).repeat(2, 1, 1), grid)
    torch.testing.assert_close(out[:, :, :14], maps[:, :, 2:], atol=1e-5, rtol=0)
    assert out[:, :, 14:].abs().max() < 1e-6  # beyond the frame-t grid's front edge: unseen
    # Ego was 1 m to the right of its t0 position: frame-t features move 1 cell right (-y).
    out = warp_to_t0(maps, _pose(y=-1.0).repeat(2, 1, 1), grid)
    torch.testing.assert_close(out[..., :7], maps[..., 1:], atol=1e-5, rtol=0)


def test_warp_rotation():
    grid = BevGrid(-4.0, 4.0, -4.0, 4.0, 1.0)
    m = torch.zeros(1, 1, 8, 8)
    m[0, 0, 6, 4] = 1.0  # centre (x, y) = (2.5, 0.5)
    # Frame t yawed +90 deg relative to t0: p_t0 = R p_t = (-0.5, 2.5) -> cell (3, 6).
    out = warp_to_t0(m, _pose(yaw=math.pi / 2).unsqueeze(0), grid)
    assert out[0, 0, 3, 6] == pytest.approx(1.0, abs=1e-4)
    assert out.sum() == pytest.approx(1.0, abs=1e-4)


@pytest.mark.parametrize("dilations, radius", [((1, 1), 2), ((1, 2, 4), 7)])
def test_temporal_fusion_sees_exactly_its_receptive_field(dilations, radius):
    """One lit cell of the oldest frame reaches the F_b cells within sum(dilations) of it
    (Chebyshev distance), no further: how far back F_b sees a car's earlier frames."""
    grid = BevGrid(-16.0, 16.0, -16.0, 16.0, 1.0)
    fusion = TemporalFusion(grid, lifted_ch=2, num_past=3, map_ch=1, out_ch=4, dilations=dilations)
    for m in fusion.modules():  # positive weights: every ReLU passes, nothing cancels
        if isinstance(m, torch.nn.Conv2d):
            torch.nn.init.constant_(m.weight, 0.1)
    fusion.eval()
    bev = torch.zeros(1, 3, 2, 32, 32)
    bev[0, 0, :, 10, 20] = 1.0
    out = fusion(bev, torch.eye(4).expand(1, 3, 4, 4), torch.zeros(1, 1, 32, 32))
    lit = out[0].abs().sum(0) > 0
    xs, ys = torch.nonzero(lit, as_tuple=True)
    assert int((xs - 10).abs().max()) == radius and int((ys - 20).abs().max()) == radius
    assert bool(lit[10 - radius : 11 + radius, 20 - radius : 21 + radius].all())
    with pytest.raises(ValueError, match="temporal_dilations"):
        bev_config(temporal_dilations=(1, 0))


def test_temporal_frames_pick_the_warped_the_unwarped_or_both_stacks():
    """A car that moved with the SDV (same cell in every unwarped frame) while the SDV drove 4 m:
    ``world`` sees it at 4 cells apart over the frames, ``ego`` in one cell; ``both`` sees both
    stacks (twice the input channels) and ``ego`` ignores the poses."""
    grid = BevGrid(-8.0, 8.0, -8.0, 8.0, 1.0)
    bev = torch.zeros(1, 2, 1, 16, 16)
    bev[0, :, 0, 10, 8] = 1.0  # frame t-1 and t0: the same cell of their own ego frames
    poses = torch.eye(4).repeat(1, 2, 1, 1)
    poses[0, 0, 0, 3] = -4.0  # frame t-1 sat 4 m behind
    fused = {}
    for frames in ("world", "ego", "both"):
        f = TemporalFusion(grid, lifted_ch=1, num_past=2, map_ch=1, out_ch=2, frames=frames)
        assert f.net[0].in_channels == (5 if frames == "both" else 3)
        for m in f.modules():  # positive weights: every ReLU passes, nothing cancels
            if isinstance(m, torch.nn.Conv2d):
                torch.nn.init.constant_(m.weight, 0.1)
        fused[frames] = f
    warped = warp_to_t0(bev[0], poses[0], grid)  # what "world" stacks
    assert warped[0, 0, 6, 8] == pytest.approx(1.0) and warped[1, 0, 10, 8] == 1.0
    ego = fused["ego"].eval()
    out = ego(bev, poses, torch.zeros(1, 1, 16, 16))
    torch.testing.assert_close(out, ego(bev, torch.eye(4).repeat(1, 2, 1, 1), bev[:, 0, :1] * 0))
    world = fused["world"].eval()
    assert not torch.allclose(
        world(bev, poses, torch.zeros(1, 1, 16, 16)),
        world(bev, torch.eye(4).repeat(1, 2, 1, 1), torch.zeros(1, 1, 16, 16)),
    )
    with pytest.raises(ValueError, match="temporal_frames"):
        TemporalFusion(grid, 1, 2, 1, 2, frames="car")


def test_index_cache_reused_per_calibration_and_bounded():
    grid = BevGrid(-10.0, 10.0, -10.0, 10.0, 1.0)
    ls = LiftSplat(grid, (16, 32), (2, 4), depth_bins(2.0, 10.0, 2.0), cache_size=2)
    K = torch.tensor([[16.0, 0.0, 16.0], [0.0, 16.0, 8.0], [0.0, 0.0, 1.0]]).view(1, 1, 3, 3)
    rig_a = _rig(0.0, (0.0, 0.0, 1.5)).view(1, 1, 4, 4)
    rig_b = _rig(0.0, (3.0, 0.0, 1.5)).view(1, 1, 4, 4)
    ctx = torch.rand(1, 1, 1, 2, 2, 4)
    logits = torch.rand(1, 1, 1, 4, 2, 4)
    out_a = ls(ctx, logits, K, rig_a)
    assert (ls.cache_misses, ls.cache_hits) == (1, 0)
    torch.testing.assert_close(ls(ctx, logits, K, rig_a), out_a)
    assert (ls.cache_misses, ls.cache_hits) == (1, 1)
    out_b = ls(ctx, logits, K, rig_b)
    assert ls.cache_misses == 2 and not torch.allclose(out_a, out_b)
    # A batch mixing both rigs hits the cache and keeps each element's own geometry.
    both = ls(
        ctx.repeat(2, 1, 1, 1, 1, 1),
        logits.repeat(2, 1, 1, 1, 1, 1),
        K.repeat(2, 1, 1, 1),
        torch.cat([rig_b, rig_a]),
    )
    assert (ls.cache_misses, ls.cache_hits) == (2, 3)
    torch.testing.assert_close(both, torch.cat([out_b, out_a]))
    ls(ctx, logits, K, _rig(0.0, (0.0, 2.0, 1.5)).view(1, 1, 4, 4))
    assert ls.cache_misses == 3 and ls.num_cached == 2


def _inputs(cfg, B=1, flow=False, seed=0):
    g = torch.Generator().manual_seed(seed)
    T, C, (H, W) = cfg.num_past, cfg.num_cameras, cfg.image_size
    K = torch.tensor([[0.8 * W, 0.0, W / 2], [0.0, 0.8 * W, H / 2], [0.0, 0.0, 1.0]]).repeat(
        B, C, 1, 1
    )
    yaws = [0.0, 0.9, -0.9, math.pi, 2.2, -2.2][:C]
    c2e = torch.stack([_rig(y, (0.0, 0.0, 1.5)) for y in yaws]).repeat(B, 1, 1, 1)
    poses = torch.stack([_pose(x=-1.0 * (T - 1 - t)) for t in range(T)]).repeat(B, 1, 1, 1)
    return dict(
        images=torch.randint(0, 256, (B, T, C, 3, H, W), dtype=torch.uint8, generator=g),
        intrinsics=K,
        cam_to_ego=c2e,
        ego_past_poses=poses,
        hd_map=torch.rand(B, cfg.map_channels, *cfg.grid.shape, generator=g),
        flow=torch.randn(B, T, C, 2, H, W, generator=g) if flow else None,
    )


def test_tiny_forward_backward_reaches_image_backbone():
    torch.manual_seed(0)
    cfg = bev_config("tiny")
    enc = BevEncoder(cfg)
    x = _inputs(cfg)
    out = enc(**x)
    assert out.shape == (1, cfg.bev_channels, *cfg.grid.shape) == (1, 16, 32, 32)
    out.square().mean().backward()
    stem = enc.image_encoder.net.trunk.model.conv_stem.weight
    assert stem.grad is not None and stem.grad.abs().sum() > 0
    assert enc.map_encoder.net.trunk.model.conv_stem.weight.grad.abs().sum() > 0


def test_flow_path_concatenates_and_is_required():
    torch.manual_seed(0)
    student = BevEncoder(bev_config("tiny", num_past=2)).eval()
    teacher = BevEncoder(bev_config("tiny", num_past=2, use_flow=True)).eval()
    x = _inputs(teacher.cfg, flow=True)
    with torch.no_grad():
        fs, _ = student.frame_maps(x["images"], x["intrinsics"], x["cam_to_ego"])
        ft, _ = teacher.frame_maps(x["images"], x["intrinsics"], x["cam_to_ego"], x["flow"])
        assert fs.shape[2] == 8 and ft.shape[2] == 16  # C, and C + C' for the teacher
        out = teacher(**x)
        out2 = teacher(**{**x, "flow": x["flow"] * 3.0})
    assert out.shape == (1, 16, 32, 32) and not torch.allclose(out, out2)
    with pytest.raises(ValueError, match="data.flow=true"):
        teacher(**{**x, "flow": None})


def test_bad_inputs_raise_clear_errors():
    enc = BevEncoder(bev_config("tiny", num_past=2))
    x = _inputs(enc.cfg)
    with pytest.raises(ValueError, match="cameras"):
        enc(**{**x, "images": x["images"][:, :, :5]})
    with pytest.raises(ValueError, match="image_size"):
        enc(**{**x, "images": x["images"][..., :80]})
    with pytest.raises(ValueError, match="map_channels"):
        enc(**{**x, "hd_map": x["hd_map"][:, :2]})
    with pytest.raises(ValueError, match="ego_past_poses"):
        enc(**{**x, "ego_past_poses": x["ego_past_poses"][:, :1]})
    with pytest.raises(ValueError, match="divisible by stride"):
        bev_config("tiny", image_size=(30, 88))


def test_channels_last_gives_same_result():
    torch.manual_seed(0)
    plain = BevEncoder(bev_config("tiny", num_past=2)).eval()
    fast = BevEncoder(bev_config("tiny", num_past=2, channels_last=True)).eval()
    fast.load_state_dict(plain.state_dict())
    x = _inputs(plain.cfg)
    with torch.no_grad():
        torch.testing.assert_close(fast(**x), plain(**x), atol=1e-4, rtol=1e-4)


def test_weights_path_loads_local_state_dict(tmp_path):
    name = "mobilenetv3_small_050"
    full = timm.create_model(name)  # a classification checkpoint: head keys must be ignored
    path = tmp_path / "w.pth"
    torch.save(full.state_dict(), path)
    enc = FusedEncoder(name, 2, 8, 4, 8, weights_path=path)  # 2-channel stem is adapted
    got = enc.trunk.model.state_dict()
    key = "blocks.0.0.conv_dw.weight"
    torch.testing.assert_close(got[key], full.state_dict()[key])
    assert got["conv_stem.weight"].shape[1] == 2
    with pytest.raises(WeightsError, match="does not exist"):
        FusedEncoder(name, 3, 8, 4, 8, weights_path=tmp_path / "nope.pth")
    torch.save(timm.create_model("tinynet_e").state_dict(), tmp_path / "other.pth")
    with pytest.raises(WeightsError, match="another architecture|shape"):
        FusedEncoder(name, 3, 8, 4, 8, weights_path=tmp_path / "other.pth")


def test_paper_preset_shapes():
    cfg = bev_config("paper", num_past=2)
    assert len(depth_bins(*cfg.depth)) == 41 and cfg.grid.shape == (200, 200) and cfg.stride == 16
    enc = BevEncoder(cfg).eval()
    x = _inputs(cfg)
    with torch.no_grad():
        maps, depth = enc.frame_maps(x["images"], x["intrinsics"], x["cam_to_ego"])
        out, depth_t0 = enc(**x, return_depth=True)
        # the depth logits are the newest frame's: frame 1 alone gives the same ones
        _, depth_1 = enc.frame_maps(x["images"][:, 1:], x["intrinsics"], x["cam_to_ego"])
    assert maps.shape == (1, 2, 64, 200, 200)
    assert depth.shape == (1, 6, 41, 8, 22) and torch.allclose(depth, depth_t0)
    assert torch.allclose(depth, depth_1, atol=1e-5)
    assert out.shape == (1, 64, 200, 200) and torch.isfinite(out).all()
