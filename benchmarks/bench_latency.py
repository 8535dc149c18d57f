"""Student vs teacher inference latency, the planning share, and training-step peak memory.

Per model preset (conf/model/<preset>.yaml), batch 1, eval mode, ``torch.no_grad``:
- INMP-S (use_flow false): end to end, ``net(batch)`` (detections -> N nearest actors -> plan).
- INMP-T (use_flow true): the network, plus the DIS backward flow O_t (``inmp.data.flow``) of the
  5 past frames x 6 cameras computed from the uint8 images as the data pipeline does (frame k
  against frame k-1; the window's first frame against the frame before it).
- The student's forward split as ``InmpNet.forward`` runs it: F_b + detection head, detection
  decoding + actor selection, and planning (sampler + E_a + E_s + E_g + LBP + conditionals + f_I).
Goals: student / teacher <= 1/4 (paper: 0.06 s vs 0.21 s on a 2080 Ti); planning <= 20 % of the
student at the paper preset (N = 16, K = 100). Student and teacher are timed alternately in
the same process (--repeats after a warm-up), so machine load hits both alike; the table
gives the best of the repeats (load from other processes only adds time) and the medians.

Peak memory of one training step (student forward + L_OC + L_OR + L_P, backward, Adam step,
batch 2) per --memory-presets, each in a fresh subprocess: peak RSS minus the RSS after
building the model, optimiser and batch. The peak is VmHWM (/proc/self/status), not
ru_maxrss: a child's ru_maxrss starts at its parent's peak across fork + exec (measured: a
71 MiB step read as 742 MiB when spawned from this benchmark after the latency part).

    python benchmarks/bench_latency.py [--presets cpu,paper] [--repeats 5]
        [--memory-presets tiny,cpu,paper] [--threads 2]
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import torch
import yaml

from inmp.data.flow import frame_flow
from inmp.grid import BevGrid
from inmp.model.detection import detect
from inmp.model.inmp import build_inmp
from inmp.model.planner import plan
from inmp.runner import CONF_DIR

ROOT = Path(__file__).resolve().parents[1]
PLANNER = {"mode": "interactive", "lbp_iters": 5, "lbp_damping": 0.5}


def _random_batch():
    spec = importlib.util.spec_from_file_location("inmp_test_fakes", ROOT / "tests" / "fakes.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.random_batch


random_batch = _random_batch()


def model_cfg(preset: str, use_flow: bool) -> dict:
    cfg = yaml.safe_load((CONF_DIR / "model" / f"{preset}.yaml").read_text())
    cfg["use_flow"] = use_flow
    return cfg


def make_batch(cfg: dict, B: int, flow: bool, seed: int = 0):
    """A contract-valid random batch with more GT agents than ``max_actors`` (all N slots used)."""
    grid = BevGrid(**cfg["grid"])
    return random_batch(B, cfg["image_size"], grid.shape, N=cfg["max_actors"] + 4, flow=flow,
                        seed=seed).validate()


def teacher_flow(images: torch.Tensor, before: np.ndarray) -> torch.Tensor:
    """O_t of every past frame and camera, as the flow caches hold it. images [1, T, C, 3, H, W]
    uint8, before [C, H, W, 3] uint8 (the frame preceding the window) -> [1, T, C, 2, H, W] float32."""
    frames = images[0].permute(0, 1, 3, 4, 2).numpy()  # [T, C, H, W, 3]
    prev = [before, *frames[:-1]]
    out = np.stack([frame_flow(frames[k], prev[k]) for k in range(len(frames))])
    return torch.from_numpy(out.astype(np.float32))[None]


def split_forward(net, batch) -> dict[str, float]:
    """Seconds of each part of ``InmpNet.forward`` at inference, called piece by piece."""
    t0 = time.perf_counter()
    F_b = net.encode(batch)
    cls_logits, reg = net.head(F_b)
    t1 = time.perf_counter()
    dets = detect(cls_logits.float(), reg.float(), net.anchors, vel_scale=net.anchor_cfg.vel_scale,
                  **net.detection_cfg)
    nodes = net.detection_nodes(batch, dets)
    t2 = time.perf_counter()
    cand, _ = net.candidates(nodes, with_gt=False)
    E_a = net.E_a(F_b, cand)
    E_s = net.E_s(cand, nodes.size, nodes.valid, nodes.cls, None)
    E_g = net.E_g(cand[:, 0], batch.route)
    plan(E_a, E_s, E_g, nodes.valid, **net.planner_cfg)
    t3 = time.perf_counter()
    return {"encode_head": t1 - t0, "detect": t2 - t1, "planning": t3 - t2, "split_total": t3 - t0}


def timed(fn) -> float:
    t = time.perf_counter()
    fn()
    return time.perf_counter() - t


def bench_preset(preset: str, repeats: int) -> dict[str, list[float]]:
    """Seconds of the student / teacher parts in each of ``repeats`` alternating runs."""
    torch.manual_seed(0)
    student = build_inmp(model_cfg(preset, False), PLANNER).eval()
    teacher = build_inmp(model_cfg(preset, True), PLANNER).eval()
    cfg = model_cfg(preset, False)
    batch = make_batch(cfg, 1, flow=False)
    tbatch = make_batch(cfg, 1, flow=True)
    H, W = cfg["image_size"]
    before = torch.randint(0, 255, (batch.images.shape[2], H, W, 3), dtype=torch.uint8).numpy()
    runs: dict[str, list[float]] = {}
    with torch.no_grad():
        for r in range(repeats + 1):  # run 0 is the warm-up
            rec = {"student": timed(lambda: student(batch))}
            t = time.perf_counter()
            tbatch.flow = teacher_flow(tbatch.images, before)
            rec["teacher_flow"] = time.perf_counter() - t
            rec["teacher_net"] = timed(lambda: teacher(tbatch))
            rec.update(split_forward(student, batch))
            if r:
                for k, v in rec.items():
                    runs.setdefault(k, []).append(v)
    runs["teacher"] = [n + f for n, f in zip(runs["teacher_net"], runs["teacher_flow"])]
    return runs


def status_mb(field: str) -> float:
    """A /proc/self/status memory field (VmRSS, VmHWM) in MiB."""
    with open("/proc/self/status") as f:
        line = next(line for line in f if line.startswith(field + ":"))
    return int(line.split()[1]) / 1024


def memory_child(preset: str) -> dict:
    """One student training step at batch 2; peak RSS above the post-build RSS (MiB)."""
    from inmp.lit.modules import InmpModule

    loss = yaml.safe_load((CONF_DIR / "loss" / "default.yaml").read_text())
    cfg = {"model": model_cfg(preset, False), "planner": PLANNER, "loss": loss, "seed": 0,
           "optim": {"lr": 1e-4, "weight_decay": 0.0, "scheduler": "none"}, "trainer": {"max_steps": 1}}
    torch.manual_seed(0)
    module = InmpModule(cfg).train()
    opt = torch.optim.Adam(module.trainable_parameters(), lr=1e-4)
    batch = make_batch(cfg["model"], 2, flow=False)
    base = status_mb("VmRSS")
    t = time.perf_counter()
    out, _ = module.forward_train(batch, 0)
    terms, _ = module.supervised(out, batch)
    module.total(terms).backward()
    opt.step()
    step_s = time.perf_counter() - t
    peak = status_mb("VmHWM")
    return {"preset": preset, "rss_after_build_mb": base, "peak_mb": peak, "step_mb": peak - base,
            "step_s": step_s}


def memory(preset: str, threads: int) -> dict:
    cmd = [sys.executable, __file__, "--memory-child", preset, "--threads", str(threads)]
    out = subprocess.run(cmd, capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--presets", default="cpu,paper")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--memory-presets", default="tiny,cpu,paper", help="'' skips the memory part")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--memory-child", help=argparse.SUPPRESS)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    cv2.setNumThreads(args.threads)
    if args.memory_child:
        print(json.dumps(memory_child(args.memory_child)))
        return
    print(f"torch threads {args.threads}, {args.repeats} repeats, load average "
          f"{tuple(round(x, 2) for x in os.getloadavg())} (shared machine)")
    print(f"{'preset':7} {'':6} {'student':>9} {'teacher':>9} {'T net':>9} {'T flow':>8} {'S/T':>6} "
          f"{'enc+head':>9} {'detect':>7} {'planning':>9} {'plan %':>7}   (ms)")
    for preset in [p for p in args.presets.split(",") if p]:
        runs = bench_preset(preset, args.repeats)
        for stat, fn in (("best", min), ("median", statistics.median)):
            m = {k: fn(v) for k, v in runs.items()}
            ms = {k: 1e3 * v for k, v in m.items()}
            print(f"{preset:7} {stat:6} {ms['student']:9.1f} {ms['teacher']:9.1f} {ms['teacher_net']:9.1f} "
                  f"{ms['teacher_flow']:8.1f} {m['student'] / m['teacher']:6.3f} {ms['encode_head']:9.1f} "
                  f"{ms['detect']:7.1f} {ms['planning']:9.1f} {100 * m['planning'] / m['split_total']:6.1f}%",
                  flush=True)
    print("goals: S/T <= 0.25; plan % <= 20 at the paper preset "
          "(plan % = planning / (enc+head + detect + planning) of the same split runs)")
    mem = [p for p in args.memory_presets.split(",") if p]
    if mem:
        print("training step (student, batch 2, fwd + bwd + Adam), fresh process per preset (MiB):")
        print(f"{'preset':7} {'RSS built':>10} {'peak':>9} {'step +MiB':>10} {'step s':>8}")
        for preset in mem:
            r = memory(preset, args.threads)
            print(f"{preset:7} {r['rss_after_build_mb']:10.0f} {r['peak_mb']:9.0f} {r['step_mb']:10.0f} "
                  f"{r['step_s']:8.2f}", flush=True)
    print(f"load average at the end {tuple(round(x, 2) for x in os.getloadavg())}")


if __name__ == "__main__":
    main()
