"""Pillar pooling: ``index_add_`` on cached indices (inmp) vs LSS's cumsum trick, fwd + bwd.

Paper-size point count: 6 cameras x 41 depth bins x 8 x 22 feature cells, 64 channels, a
200 x 200 grid, with the real frustum geometry of a nuScenes-like rig (so cell collisions are
realistic). Prints both times, the speed ratio (goal >= 5x against LSS as written, which sorts
every call) and the max abs differences of outputs and gradients (goal <= 1e-4). Then the peak
memory of one BevEncoder fwd + bwd per preset (each in a fresh subprocess, via VmHWM).

    python benchmarks/bench_pooling.py [--frames 1] [--reps 10] [--threads 2] [--no-memory]
"""

from __future__ import annotations

import argparse
import math
import subprocess
import sys
import time

import torch

from inmp.jobs.config import group_config
from inmp.jobs.schema import build
from inmp.model.bev import (
    BevEncoder,
    depth_bins,
    frustum_to_ego,
    make_frustum,
    points_to_cells,
    splat,
)


class QuickCumsum(torch.autograd.Function):
    """LSS (Philion & Fidler 2020, ``tools.QuickCumsum``): sum runs of equal sorted ranks."""

    @staticmethod
    def forward(ctx, x, geom, ranks):
        x = x.cumsum(0)
        kept = torch.ones(x.shape[0], device=x.device, dtype=torch.bool)
        kept[:-1] = ranks[1:] != ranks[:-1]
        x, geom = x[kept], geom[kept]
        x = torch.cat((x[:1], x[1:] - x[:-1]))
        ctx.save_for_backward(kept)
        ctx.mark_non_differentiable(geom)
        return x, geom

    @staticmethod
    def backward(ctx, gradx, gradgeom):
        (kept,) = ctx.saved_tensors
        back = torch.cumsum(kept, 0)
        back[kept] -= 1
        return gradx[back], None, None


def bev_config(preset: str):
    """The BevConfig of ``conf/model/<preset>.yaml``."""
    return build(group_config("model", preset)["bev"])


def lss_pool(x: torch.Tensor, cells: torch.Tensor, num_cells: int, presorted=None) -> torch.Tensor:
    """LSS voxel pooling: drop outside points, sort by rank, cumsum trick, scatter to the grid.

    ``presorted`` = (order, ranks) skips the per-call filter + argsort (a cached variant).
    """
    if presorted is None:
        keep = cells < num_cells
        idx = keep.nonzero().squeeze(1)
        ranks = cells[idx]
        order = ranks.argsort()
        order, ranks = idx[order], ranks[order]
    else:
        order, ranks = presorted
    y, cell = QuickCumsum.apply(x[order], ranks, ranks)
    out = x.new_zeros(num_cells, x.shape[1])
    out[cell] = y
    return out


def paper_rig(B: int) -> tuple[torch.Tensor, torch.Tensor]:
    """nuScenes-like 6-camera rig for 128x352 images: intrinsics [B,6,3,3], cam_to_ego [B,6,4,4]."""
    r_front = torch.tensor([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    K = torch.tensor([[220.0, 0.0, 176.0], [0.0, 220.0, 64.0], [0.0, 0.0, 1.0]]).repeat(B, 6, 1, 1)
    rigs = []
    for yaw, x, y in (
        (0, 1.7, 0),
        (0.96, 1.5, 0.5),
        (-0.96, 1.5, -0.5),
        (math.pi, -1.0, 0),
        (1.9, 0.0, 0.5),
        (-1.9, 0.0, -0.5),
    ):
        m = torch.eye(4)
        c, s = math.cos(yaw), math.sin(yaw)
        m[:3, :3] = torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ r_front
        m[:3, 3] = torch.tensor([x, y, 1.5])
        rigs.append(m)
    return K, torch.stack(rigs).repeat(B, 1, 1, 1)


def _time_interleaved(fns: dict, reps: int) -> dict[str, tuple[float, float]]:
    """(min, median) seconds per function, run round-robin so load bursts hit all alike.

    On a shared machine the minimum is the stable statistic; the median shows the contention.
    """
    for fn in fns.values():
        fn()  # warm-up
    ts: dict[str, list[float]] = {k: [] for k in fns}
    for _ in range(reps):
        for k, fn in fns.items():
            t = time.perf_counter()
            fn()
            ts[k].append(time.perf_counter() - t)
    return {k: (min(v), sorted(v)[len(v) // 2]) for k, v in ts.items()}


def bench_pooling(frames: int, reps: int, channels: int = 64) -> None:
    cfg = bev_config("paper")
    X, Y = cfg.grid.shape
    K, c2e = paper_rig(1)
    frustum = make_frustum(cfg.image_size, cfg.feat_size, depth_bins(*cfg.depth))
    rig_cells = points_to_cells(
        frustum_to_ego(frustum, K[0], c2e[0]), cfg.grid, cfg.z_bounds
    ).reshape(-1)
    rig_valid = rig_cells < X * Y
    # inmp: LiftSplat.forward's layout, one dump cell per frame. LSS: dropped points are filtered.
    cells = torch.cat([rig_cells + f * (X * Y + 1) for f in range(frames)])
    n_cells = frames * (X * Y + 1)
    lss_cells = torch.cat(
        [torch.where(rig_valid, rig_cells + f * X * Y, frames * X * Y) for f in range(frames)]
    )
    valid = rig_valid.repeat(frames)
    P = cells.numel()
    g = torch.Generator().manual_seed(0)
    feats = torch.randn(P, channels, generator=g)
    w_out = torch.randn(frames, X * Y, channels, generator=g)

    x = feats.clone().requires_grad_(True)

    def run_index_add():
        x.grad = None
        out = splat(x, cells, n_cells).view(frames, X * Y + 1, channels)[:, : X * Y]
        out.backward(w_out)
        return out.detach(), x.grad

    def run_lss(presorted=None):
        x.grad = None
        out = lss_pool(x, lss_cells, frames * X * Y, presorted).view(frames, X * Y, channels)
        out.backward(w_out)
        return out.detach(), x.grad

    idx = valid.nonzero().squeeze(1)
    order = lss_cells[idx].argsort()
    presorted = (idx[order], lss_cells[idx][order])

    out_a, grad_a = run_index_add()
    out_b, grad_b = run_lss()
    with torch.no_grad():  # float64 ground truth of the sums
        exact = torch.zeros(n_cells, channels, dtype=torch.float64).index_add_(
            0, cells, feats.double()
        )
        exact = exact.view(frames, X * Y + 1, channels)[:, : X * Y].float()
    t = _time_interleaved({"a": run_index_add, "b": run_lss, "c": lambda: run_lss(presorted)}, reps)
    (ta, ma), (tb, mb), (tc, mc) = t["a"], t["b"], t["c"]
    print(
        f"points {P} ({frames} frame(s) x 6 cams x 41 x 8 x 22), {channels} ch, grid {X}x{Y}, "
        f"kept {int(valid.sum())}, threads {torch.get_num_threads()}; min (median) of {reps}"
    )
    print(f"  index_add_ (cached indices)   fwd+bwd {ta * 1e3:7.2f} ms ({ma * 1e3:7.2f})")
    print(
        f"  LSS cumsum (sort every call)  fwd+bwd {tb * 1e3:7.2f} ms ({mb * 1e3:7.2f})   "
        f"ratio {tb / ta:5.2f}x (goal >= 5x)"
    )
    print(
        f"  LSS cumsum (presorted)        fwd+bwd {tc * 1e3:7.2f} ms ({mc * 1e3:7.2f})   "
        f"ratio {tc / ta:5.2f}x"
    )
    print(
        f"  max |index_add - LSS|  out {(out_a - out_b).abs().max():.2e}  grad "
        f"{(grad_a[valid] - grad_b[valid]).abs().max():.2e} (goal <= 1e-4)"
    )
    print(
        f"  max |x - float64 sum|  index_add {(out_a - exact).abs().max():.2e}  "
        f"LSS {(out_b - exact).abs().max():.2e}"
    )


def _status_mib(field: str) -> float:
    with open("/proc/self/status") as f:
        return next(int(line.split()[1]) for line in f if line.startswith(field)) / 1024


def _reset_peak_rss() -> float:
    """Current RSS in MiB, after resetting the kernel's high-water mark (Linux >= 4.0)."""
    with open("/proc/self/clear_refs", "w") as f:
        f.write("5")
    return _status_mib("VmRSS:")


def _peak_rss() -> float:
    return _status_mib("VmHWM:")


def memory_one(preset: str, batch: int) -> None:
    """Child process: peak RSS of one BevEncoder fwd + bwd (printed as one line).

    The kernel's peak-RSS counter is reset after the model and inputs exist, so the increment
    is what one (cold) fwd + bwd adds; torch's CPU allocator has no peak statistics.
    """
    torch.manual_seed(0)
    cfg = bev_config(preset)
    enc = BevEncoder(cfg)
    T, (H, W) = cfg.num_past, cfg.image_size
    K, c2e = paper_rig(batch)
    K = K * torch.tensor([W / 352, H / 128, 1.0]).view(1, 1, 3, 1)
    x = dict(
        images=torch.randint(0, 256, (batch, T, 6, 3, H, W), dtype=torch.uint8),
        intrinsics=K,
        cam_to_ego=c2e,
        ego_past_poses=torch.eye(4).repeat(batch, T, 1, 1),
        hd_map=torch.rand(batch, cfg.map_channels, *cfg.grid.shape),
    )
    base = _reset_peak_rss()
    t = time.perf_counter()
    enc(**x).square().mean().backward()
    dt = time.perf_counter() - t
    peak = _peak_rss()
    n = sum(p.numel() for p in enc.parameters())
    print(
        f"  {preset:6s} B={batch} T={T} {H}x{W} grid {cfg.grid.nx}x{cfg.grid.ny} "
        f"params {n / 1e6:5.2f}M  peak RSS {peak:7.0f} MiB (+{peak - base:6.0f} MiB for fwd+bwd)  "
        f"{dt:6.2f} s"
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=1)
    ap.add_argument("--reps", type=int, default=30)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--no-memory", action="store_true")
    ap.add_argument("--memory-child", nargs=2, metavar=("PRESET", "BATCH"), help=argparse.SUPPRESS)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    if a.memory_child:
        memory_one(a.memory_child[0], int(a.memory_child[1]))
        return
    bench_pooling(a.frames, a.reps)
    if not a.no_memory:
        print("BevEncoder fwd+bwd memory (fresh process each):")
        for preset in ("tiny", "cpu", "paper"):
            subprocess.run(
                [
                    sys.executable,
                    __file__,
                    "--threads",
                    str(a.threads),
                    "--memory-child",
                    preset,
                    "1",
                ],
                check=True,
            )


if __name__ == "__main__":
    main()
