"""The metrics' states reduce under DDP: 2 gloo ranks on split data == 1 process on all of it."""

from __future__ import annotations

import math
import socket

import torch
import torch.distributed as dist
import torch.multiprocessing as mp

from inmp.metrics import ClosedLoopStats, DetectionAP, MinMSD, PlanningL2, PredictionL2

WORLD = 2
NUM_BATCHES = 5  # uneven: rank 0 gets batches 0, 2, 4 and rank 1 gets 1, 3
F = 8


def _batches() -> list[dict]:
    """Deterministic made-up batches with every field the metrics read."""
    g = torch.Generator().manual_seed(123)
    out = []
    for i in range(NUM_BATCHES):
        B, D, N = 3, 10, 6
        gt_boxes = torch.rand(B, N, 7, generator=g) * 10
        gt_cls = torch.randint(1, 3, (B, N), generator=g)
        src = torch.randint(0, N, (B, D), generator=g)
        det = dict(
            pred_boxes=gt_boxes.gather(1, src[..., None].expand(-1, -1, 7))
            + 0.5 * torch.randn(B, D, 7, generator=g),
            pred_scores=torch.rand(B, D, generator=g),
            pred_cls=gt_cls.gather(1, src),
            pred_valid=torch.rand(B, D, generator=g) < 0.8,
            gt_boxes=gt_boxes,
            gt_cls=gt_cls,
            gt_valid=torch.rand(B, N, generator=g) < 0.8,
        )
        out.append(
            dict(
                det=det,
                pred_traj=torch.randn(B, D, F, 2, generator=g),
                gt_future=torch.randn(B, N, F, 2, generator=g),
                gt_future_valid=torch.rand(B, N, F, generator=g) < 0.9,
                samples=torch.randn(B, 12, 5, F, 2, generator=g),
                msd_gt=torch.randn(B, 5, F, 2, generator=g),
                msd_valid=torch.rand(B, 5, generator=g) < 0.7,
                plan=torch.randn(B, F, 2, generator=g),
                expert=torch.randn(B, F, 2, generator=g),
                episode=dict(
                    success=i % 2 == 0,
                    collision=i % 2 == 1,
                    offroad=False,
                    timeout=False,
                    on_route_time=float(i),
                    drive_time=float(i + 1),
                    plan_times=torch.rand(i + 1, generator=g).tolist(),
                ),
            )
        )
    return out


def _run(batches: list[dict]) -> dict[str, float]:
    metrics = [
        DetectionAP(thresholds=(0.5, 1.0, 2.0)),
        PredictionL2(),
        MinMSD(),
        PlanningL2(),
        ClosedLoopStats(),
    ]
    for b in batches:
        metrics[0].update(**b["det"])
        metrics[1].update(b["pred_traj"], b["gt_future"], b["gt_future_valid"], **b["det"])
        metrics[2].update(b["samples"], b["msd_gt"], b["msd_valid"])
        metrics[3].update(b["plan"], b["expert"])
        metrics[4].update(b["episode"])
    out = {}
    for m in metrics:
        out.update({k: float(v) for k, v in m.compute().items()})
    return out


def _worker(rank: int, port: int, want: dict[str, float]) -> None:
    torch.set_num_threads(1)
    dist.init_process_group(
        "gloo", init_method=f"tcp://127.0.0.1:{port}", rank=rank, world_size=WORLD
    )
    try:
        got = _run(_batches()[rank::WORLD])
        bad = {
            k: (got[k], v)
            for k, v in want.items()
            if not (
                math.isclose(got[k], v, rel_tol=1e-9, abs_tol=1e-12)
                or (math.isnan(v) and math.isnan(got[k]))
            )
        }
        assert not bad, f"rank {rank}: DDP != single process: {bad}"
    finally:
        dist.destroy_process_group()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_metrics_reduce_across_two_gloo_ranks():
    want = _run(_batches())
    assert (
        0 < want["AP_vehicle@2.0"] < 1 and want["L2_agents"] > 0 and want["episodes"] == NUM_BATCHES
    )
    mp.spawn(_worker, args=(_free_port(), want), nprocs=WORLD, join=True)
