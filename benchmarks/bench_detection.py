"""Speed of detection target assignment + L_OC/L_OR on the paper's grid (CPU).

200 x 200 cells, A = 3 anchors, 30 GT agents per sample, batch 2; medians of a few calls.
Also times the windowed assignment against the dense one it replaces (IoU of every anchor with
every GT) side by side on a 48 x 48 grid, where the dense one fits in memory. On shared cores
``OMP_NUM_THREADS=1`` gives steadier numbers.
Run: python benchmarks/bench_detection.py
"""

from __future__ import annotations

import math
import os
import statistics
import time

import torch

from inmp import PEDESTRIAN, VEHICLE
from inmp.core.grid import BevGrid
from inmp.losses.detection import l_oc, l_or
from inmp.model.boxes import rotated_iou_pairs
from inmp.model.detection import AnchorConfig, DetectionHead, assign_targets, detect, make_anchors


def random_gt(b: int, n: int, extent: float, gen: torch.Generator) -> tuple[torch.Tensor, ...]:
    cls = torch.where(torch.rand(b, n, generator=gen) < 0.7, VEHICLE, PEDESTRIAN)
    veh = cls == VEHICLE
    w = torch.where(
        veh,
        1.7 + 0.4 * torch.rand(b, n, generator=gen),
        0.5 + 0.3 * torch.rand(b, n, generator=gen),
    )
    l = torch.where(veh, 4.0 + 1.0 * torch.rand(b, n, generator=gen), w)
    xy = (torch.rand(b, n, 2, generator=gen) * 2 - 1) * extent
    yaw = (torch.rand(b, n, generator=gen) * 2 - 1) * math.pi
    v = torch.randn(b, n, 2, generator=gen) * 5
    boxes = torch.cat((xy, w[..., None], l[..., None], yaw[..., None], v), -1)
    return boxes, cls.long(), torch.ones(b, n, dtype=torch.bool)


def timed(fn, reps: int = 5) -> float:
    """Median seconds per call (the median resists other jobs sharing the cores)."""
    fn()
    times = []
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def main() -> None:
    gen = torch.Generator().manual_seed(0)
    cfg = AnchorConfig()
    grid = BevGrid()
    anchors = make_anchors(grid, cfg)
    gt = random_gt(2, 30, 45.0, gen)
    x, y = grid.shape
    cls_logits = torch.randn(2, x, y, cfg.num_anchors, 3, requires_grad=True)
    reg = torch.randn(2, x, y, cfg.num_anchors, 8, requires_grad=True)

    def step() -> None:
        t = assign_targets(anchors, *gt, cfg)
        loss = l_oc(cls_logits, t.labels) + l_or(reg, t.reg_targets, t.labels)
        loss.backward()

    t_assign = timed(lambda: assign_targets(anchors, *gt, cfg))
    t_step = timed(step)
    print(
        f"grid {x}x{y}x{cfg.num_anchors}, 30 GT/sample, B=2, "
        f"torch threads={torch.get_num_threads()}, "
        f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores"
    )
    print(
        f"assign_targets: {t_assign * 1e3:.1f} ms; assign + L_OC + L_OR fwd+bwd: "
        f"{t_step * 1e3:.1f} ms (goal < 500 ms: {t_step / 0.5:.2f} of budget)"
    )

    head = DetectionHead(64, cfg.num_anchors)
    with torch.no_grad():
        c, r = head(torch.randn(2, 64, x, y))
        c[..., 1] += 8 * (torch.rand(c.shape[:-1], generator=gen) < 1e-3)  # ~360 confident anchors
    t_det = timed(lambda: detect(c, r, anchors, pre_nms_topk=1000), reps=3)
    print(f"detect (softmax, top-1000, rotated NMS): {t_det * 1e3:.1f} ms")

    small = BevGrid(-12, 12, -12, 12, 0.5)
    a_small = make_anchors(small, cfg)
    gt_s = random_gt(2, 30, 11.0, gen)

    def dense() -> None:  # the reference without the centre-distance prefilter: every pair clipped
        flat = a_small.reshape(-1, 5)
        for bi in range(2):
            g = gt_s[0][bi]
            iou = rotated_iou_pairs(flat.repeat_interleave(len(g), 0), g.repeat(len(flat), 1))
            iou.view(len(flat), len(g)).max(1)

    t_win = timed(lambda: assign_targets(a_small, *gt_s, cfg), reps=3)
    t_dense = timed(dense, reps=1)
    print(
        f"{small.nx}x{small.ny}x{cfg.num_anchors} grid: windowed assignment {t_win * 1e3:.1f} ms "
        f"vs all-pairs IoU {t_dense * 1e3:.1f} ms (ratio {t_dense / t_win:.1f}x)"
    )


if __name__ == "__main__":
    main()
