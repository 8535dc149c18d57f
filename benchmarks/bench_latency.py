"""Student vs teacher inference latency, full vs streaming, the planning share, the closed-loop
time per episode, and training-step peak memory.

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

Streaming (``inmp.model.streaming``, what the closed loop runs): each planning step lifts only
the window's new frame and reuses the 4 older lifted maps. Timed in the same repeats, on a
stream of random frames driving straight ahead (window i = frames i .. i+4, so each step
brings exactly one new frame): the student step ``net(batch)`` under ``streamed``, and the
teacher's with the one new DIS flow pair (the full teacher computes all 5). Ratios are
streaming / full of the same repeats; goal: student <= 0.35. The planning share of a
streaming step (same split) is printed beside the full one's.

Closed loop (--cl-presets, default cpu): untrained INMP-S (and with --cl-teacher INMP-T)
driving ``--cl-episodes`` default merge episodes (capped at --cl-max-steps simulation steps)
with ``NetworkPolicy(streaming=False)`` and ``(streaming=True)`` alternately in this process;
the wall time per episode includes the world, the rendered cameras (the simulated sensor),
the Sample assembly, the flow and the network. Streaming drives the same episode (its F_b is
the full one's), so the step counts match. Goal: streaming <= 0.5x full.

Peak memory of one training step (student forward + L_OC + L_OR + L_P, backward, Adam step,
batch 2) per --memory-presets, each in a fresh subprocess: peak RSS minus the RSS after
building the model, optimiser and batch. The peak is VmHWM (/proc/self/status), not
ru_maxrss: a child's ru_maxrss starts at its parent's peak across fork + exec (measured: a
71 MiB step read as 742 MiB when spawned from this benchmark after the latency part).

    python benchmarks/bench_latency.py [--presets cpu,paper] [--repeats 5]
        [--memory-presets tiny,cpu,paper] [--threads 2] [--device cpu]
        [--cl-presets cpu] [--cl-episodes 1] [--cl-max-steps 100] [--cl-teacher]
"""

from __future__ import annotations

import argparse
import dataclasses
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
from omegaconf import OmegaConf

from inmp.data.flow import frame_flow
from inmp.jobs.config import conf_dir, group_config
from inmp.jobs.schema import build, build_net
from inmp.model.detection import detect
from inmp.model.planner import plan
from inmp.model.streaming import StreamingBev, streamed

ROOT = Path(__file__).resolve().parents[1]
PLANNER = group_config("planner", "interactive")


def _random_batch():
    spec = importlib.util.spec_from_file_location(
        "inmp_test_fakes", ROOT / "tests" / "helpers" / "fakes.py"
    )
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.random_batch


random_batch = _random_batch()


def model_cfg(preset: str, use_flow: bool) -> dict:
    return group_config("model", preset, {"bev": {"use_flow": use_flow}})


def make_batch(cfg: dict, B: int, flow: bool, seed: int = 0):
    """A contract-valid random batch with more GT agents than ``max_actors`` (all N slots used)."""
    grid = build(cfg["bev"]["grid"])
    return random_batch(
        B, cfg["bev"]["image_size"], grid.shape, N=cfg["max_actors"] + 4, flow=flow, seed=seed
    ).validate()


def teacher_flow(images: torch.Tensor, before: np.ndarray) -> torch.Tensor:
    """O_t of every past frame and camera, as the flow caches hold it. images [1, T, C, 3, H, W]
    uint8, before [C, H, W, 3] uint8 (the frame preceding the window) -> [1, T, C, 2, H, W]
    float32."""
    frames = images[0].permute(0, 1, 3, 4, 2).cpu().numpy()  # [T, C, H, W, 3]
    prev = [before, *frames[:-1]]
    out = np.stack([frame_flow(frames[k], prev[k]) for k in range(len(frames))])
    return torch.from_numpy(out.astype(np.float32))[None].to(images.device)


class FrameStream:
    """Random camera frames of a straight drive, cut into the windows a closed loop sees.

    template: a batch (B = 1) whose rig, poses (a constant speed, so successive windows agree),
    map and agents every window keeps. Window i holds frames i .. i+T-1 under keys i .. i+T-1.
    With ``flow`` each frame's DIS flow against the frame before is computed when the frame
    is first used (as ``LiveObserver`` does) and its seconds left in ``flow_s``."""

    def __init__(self, template, flow: bool, seed: int = 1) -> None:
        self.template, self.flow = template, flow
        self.T, self.C, _, self.H, self.W = template.images.shape[1:]
        self.gen = torch.Generator().manual_seed(seed)
        self.frames: list[np.ndarray] = []  # [C, H, W, 3] uint8
        self.flows: list[np.ndarray] = []  # [C, 2, H, W] float32
        self.flow_s = 0.0

    def _frame(self, k: int) -> np.ndarray:
        while len(self.frames) <= k:
            img = torch.randint(
                0, 255, (self.C, self.H, self.W, 3), generator=self.gen, dtype=torch.uint8
            )
            self.frames.append(img.numpy())
        return self.frames[k]

    def window(self, i: int):
        """The batch of window i (meta ``frame_steps`` = its keys)."""
        keys = list(range(i, i + self.T))
        frames = np.stack([self._frame(k) for k in keys])
        device = self.template.images.device
        images = torch.from_numpy(frames).permute(0, 1, 4, 2, 3)[None].to(device)
        flow, self.flow_s = None, 0.0
        if self.flow:
            t = time.perf_counter()
            for k in range(len(self.flows), keys[-1] + 1):
                self.flows.append(
                    frame_flow(self._frame(k), self._frame(max(k - 1, 0))).astype(np.float32)
                )
            self.flow_s = time.perf_counter() - t
            flow = torch.from_numpy(np.stack([self.flows[k] for k in keys]))[None].to(device)
        return dataclasses.replace(
            self.template,
            images=images,
            flow=flow,
            meta=[{"source": "bench", "episode": 0, "frame_steps": keys}],
        )


def split_forward(net, batch) -> dict[str, float]:
    """Seconds of each part of ``InmpNet.forward`` at inference, called piece by piece."""
    t0 = time.perf_counter()
    F_b = net.encode(batch)
    cls_logits, reg = net.head(F_b)
    sync()
    t1 = time.perf_counter()
    dets = detect(
        cls_logits.float(),
        reg.float(),
        net.anchors,
        vel_scale=net.anchor_cfg.vel_scale,
        **net.detection_cfg,
    )
    nodes = net.detection_nodes(batch, dets)
    sync()
    t2 = time.perf_counter()
    cand, _ = net.candidates(nodes, with_gt=False, route=batch.route)
    E_a = net.E_a(F_b, cand, nodes.state)  # as InmpNet.forward (kinematic unary needs the state)
    E_s = net.E_s(cand, nodes.size, nodes.valid, nodes.cls, None)
    E_g = net.E_g(cand[:, 0], batch.route)
    plan(E_a, E_s, E_g, nodes.valid, **net.planner_cfg)
    sync()
    t3 = time.perf_counter()
    return {"encode_head": t1 - t0, "detect": t2 - t1, "planning": t3 - t2, "split_total": t3 - t0}


def sync() -> None:
    """Wait for queued GPU work, so a timer measures it (a no-op on CPU)."""
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        torch.cuda.synchronize()


def timed(fn) -> float:
    sync()
    t = time.perf_counter()
    fn()
    sync()
    return time.perf_counter() - t


def bench_preset(preset: str, repeats: int, device: str = "cpu") -> dict[str, list[float]]:
    """Seconds of the student / teacher parts, full and streaming (``s_`` keys), in each of
    ``repeats`` alternating runs."""
    torch.manual_seed(0)
    student = build_net(model_cfg(preset, False), PLANNER).to(device).eval()
    teacher = build_net(model_cfg(preset, True), PLANNER).to(device).eval()
    cfg = model_cfg(preset, False)
    batch = make_batch(cfg, 1, flow=False).to(device)
    tbatch = make_batch(cfg, 1, flow=True).to(device)
    H, W = cfg["image_size"]
    before = torch.randint(0, 255, (batch.images.shape[2], H, W, 3), dtype=torch.uint8).numpy()
    s_stream, t_stream = FrameStream(batch, flow=False), FrameStream(batch, flow=True)
    s_state, t_state = StreamingBev(student.encoder), StreamingBev(teacher.encoder)
    runs: dict[str, list[float]] = {}
    with torch.no_grad():
        for r in range(repeats + 1):  # run 0 is the warm-up (and fills the streaming states)
            rec = {"student": timed(lambda: student(batch))}
            t = time.perf_counter()
            tbatch.flow = teacher_flow(tbatch.images, before)
            rec["teacher_flow"] = time.perf_counter() - t
            rec["teacher_net"] = timed(lambda: teacher(tbatch))
            rec.update(split_forward(student, batch))
            with streamed(student, s_state):
                b = s_stream.window(2 * r)
                rec["s_student"] = timed(lambda: student(b))
                b = s_stream.window(2 * r + 1)
                rec.update({f"s_{k}": v for k, v in split_forward(student, b).items()})
            tb = t_stream.window(r)
            rec["s_teacher_flow"] = t_stream.flow_s
            with streamed(teacher, t_state):
                rec["s_teacher_net"] = timed(lambda: teacher(tb))
            if r:
                for k, v in rec.items():
                    runs.setdefault(k, []).append(v)
    T = batch.images.shape[1]
    # each window after the first brings exactly one new frame; anything else is a bench bug
    assert s_state.lifted == T + 2 * repeats + 1 and t_state.lifted == T + repeats, (
        s_state.lifted,
        t_state.lifted,
        s_state.resets,
        t_state.resets,
    )
    for prefix in ("", "s_"):
        runs[f"{prefix}teacher"] = [
            n + f for n, f in zip(runs[f"{prefix}teacher_net"], runs[f"{prefix}teacher_flow"])
        ]
    return runs


def data_cfg(model: dict) -> dict:
    """The data config a checkpoint of ``model`` would carry (conf/data/synthetic.yaml)."""
    data = yaml.safe_load((conf_dir() / "data" / "synthetic.yaml").read_text())
    data = {**data, "cache_dir": None}
    # image size, grid and window follow the model (${model.bev.image_size}, ...)
    return OmegaConf.to_container(OmegaConf.create({"model": model, "data": data}), resolve=True)[
        "data"
    ]


def untrained_module(preset: str, use_flow: bool, device: str):
    """INMP-T / INMP-S of ``preset`` with random weights, eval mode (latency does not need
    training; streaming drives the same episode either way)."""
    from inmp.lit.modules import StudentModule, TeacherModule

    cfg = {
        "model": model_cfg(preset, use_flow),
        "planner": PLANNER,
        "seed": 0,
        "loss": group_config("loss", "default", {"do": False, "dp": False, "df": False}),
        "optim": group_config("optim", "adam", {"lr": 1e-4, "scheduler": "none"}),
        "trainer": {"max_steps": 1},
    }
    torch.manual_seed(0)
    return (TeacherModule if use_flow else StudentModule)(cfg).to(device).eval()


def bench_closed_loop(
    preset: str, use_flow: bool, episodes: int, max_steps: int, device: str
) -> dict[bool, list[dict]]:
    """Episode records (``drive``) per streaming flag, the flags alternating per episode."""
    from inmp.closed_loop.episodes import drive
    from inmp.closed_loop.policies import NetworkPolicy
    from inmp.world.sim import World, WorldConfig

    module = untrained_module(preset, use_flow, device)
    data = data_cfg(module.cfg["model"])
    policies = {s: NetworkPolicy(module, data, device=device, streaming=s) for s in (False, True)}
    recs: dict[bool, list[dict]] = {False: [], True: []}
    for seed in range(30000, 30000 + episodes):
        for s in (False, True):
            recs[s].append(drive(World(WorldConfig(), seed), policies[s], max_steps))
    return recs


def status_mb(field: str) -> float:
    """A /proc/self/status memory field (VmRSS, VmHWM) in MiB."""
    with open("/proc/self/status") as f:
        line = next(line for line in f if line.startswith(field + ":"))
    return int(line.split()[1]) / 1024


def memory_child(preset: str) -> dict:
    """One student training step at batch 2; peak RSS above the post-build RSS (MiB)."""
    from inmp.lit.modules import InmpModule

    cfg = {
        "model": model_cfg(preset, False),
        "planner": PLANNER,
        "loss": group_config("loss", "default"),
        "seed": 0,
        "optim": group_config("optim", "adam", {"lr": 1e-4, "scheduler": "none"}),
        "trainer": {"max_steps": 1},
    }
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
    return {
        "preset": preset,
        "rss_after_build_mb": base,
        "peak_mb": peak,
        "step_mb": peak - base,
        "step_s": step_s,
    }


def memory(preset: str, threads: int) -> dict:
    cmd = [sys.executable, __file__, "--memory-child", preset, "--threads", str(threads)]
    out = subprocess.run(cmd, capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def print_latency(preset: str, runs: dict[str, list[float]]) -> None:
    """The full-recompute table rows of one preset (best and median of the repeats)."""
    for stat, fn in (("best", min), ("median", statistics.median)):
        m = {k: fn(v) for k, v in runs.items()}
        ms = {k: 1e3 * v for k, v in m.items()}
        print(
            f"{preset:7} {stat:6} {ms['student']:9.1f} {ms['teacher']:9.1f} "
            f"{ms['teacher_net']:9.1f} {ms['teacher_flow']:8.1f} "
            f"{m['student'] / m['teacher']:6.3f} {ms['encode_head']:9.1f} "
            f"{ms['detect']:7.1f} {ms['planning']:9.1f} "
            f"{100 * m['planning'] / m['split_total']:6.1f}%",
            flush=True,
        )


def print_streaming(preset: str, runs: dict[str, list[float]]) -> None:
    """Streaming vs full of the same repeats: student, teacher (+ flow) and teacher net only."""
    for stat, fn in (("best", min), ("median", statistics.median)):
        m = {k: fn(v) for k, v in runs.items()}
        ms = {k: 1e3 * v for k, v in m.items()}
        print(
            f"{preset:7} {stat:6} {ms['student']:8.1f} {ms['s_student']:8.1f} "
            f"{m['s_student'] / m['student']:7.3f} {ms['teacher']:8.1f} {ms['s_teacher']:8.1f} "
            f"{m['s_teacher'] / m['teacher']:7.3f} {m['s_teacher_net'] / m['teacher_net']:7.3f} "
            f"{100 * m['planning'] / m['split_total']:7.1f}% "
            f"{100 * m['s_planning'] / m['s_split_total']:7.1f}%",
            flush=True,
        )


def print_closed_loop(preset: str, model: str, recs: dict[bool, list[dict]]) -> None:
    """Wall time per episode, full vs streaming, and where it goes (s per episode): the
    network, the DIS flow, the cameras (the simulated sensor), the Sample assembly, and the
    rest (world, tracker); then the network time per planning step."""

    def per_episode(s: bool, key: str) -> float:
        return statistics.mean(sum(r[key]) if key.endswith("times") else r[key] for r in recs[s])

    steps = [len(r["net_times"]) for r in recs[False]]
    same = [len(r["net_times"]) for r in recs[True]] == steps
    wall = {s: per_episode(s, "wall_time") for s in recs}
    for s in (False, True):
        net, flow, render = (per_episode(s, k) for k in ("net_times", "flow_times", "render_times"))
        assemble = per_episode(s, "plan_times") - net - flow
        rest = wall[s] - net - flow - render - assemble
        ratio = f"{wall[True] / wall[False]:7.3f}" if s else f"{'':7}"
        print(
            f"{preset:7} {model:8} {'stream' if s else 'full':6} {len(steps):4d} "
            f"{statistics.mean(steps):6.1f} {wall[s]:8.2f} {ratio} {net:7.2f} {flow:6.2f} "
            f"{render:7.2f} {assemble:7.2f} {rest:6.2f} {1e3 * net / statistics.mean(steps):9.1f}"
            f"{'' if same or not s else '  (step counts differ!)'}",
            flush=True,
        )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--presets", default="cpu,paper")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--memory-presets", default="tiny,cpu,paper", help="'' skips the memory part")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--device", default="cpu", help="cpu | cuda (latency and closed loop)")
    ap.add_argument("--cl-presets", default="cpu", help="'' skips the closed-loop part")
    ap.add_argument("--cl-episodes", type=int, default=1)
    ap.add_argument("--cl-max-steps", type=int, default=100, help="simulation steps (10 Hz)")
    ap.add_argument("--cl-teacher", action="store_true", help="also drive INMP-T")
    ap.add_argument("--memory-child", help=argparse.SUPPRESS)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    cv2.setNumThreads(args.threads)
    if args.memory_child:
        print(json.dumps(memory_child(args.memory_child)))
        return
    where = (
        torch.cuda.get_device_name() if args.device == "cuda" else f"cpu, {os.cpu_count()} cores"
    )
    print(
        f"device {args.device} ({where}), torch threads {args.threads}, {args.repeats} repeats, "
        f"load average {tuple(round(x, 2) for x in os.getloadavg())} (shared machine)"
    )
    presets = [p for p in args.presets.split(",") if p]
    runs = {p: bench_preset(p, args.repeats, args.device) for p in presets}
    print(
        f"{'preset':7} {'':6} {'student':>9} {'teacher':>9} {'T net':>9} {'T flow':>8} {'S/T':>6} "
        f"{'enc+head':>9} {'detect':>7} {'planning':>9} {'plan %':>7}   (ms, full recompute)"
    )
    for p in presets:
        print_latency(p, runs[p])
    print(
        "goals: S/T <= 0.25; plan % <= 20 at the paper preset "
        "(plan % = planning / (enc+head + detect + planning) of the same split runs)"
    )
    print(
        "streaming (1 new frame per step) vs full recompute (5 frames), same repeats (ms); "
        "T = net + DIS flow (full: 5 pairs, streaming: 1)"
    )
    print(
        f"{'preset':7} {'':6} {'S full':>8} {'S strm':>8} {'S ratio':>7} {'T full':>8} "
        f"{'T strm':>8} {'T ratio':>7} {'Tnet r':>7} {'plan% F':>8} {'plan% S':>8}"
    )
    for p in presets:
        print_streaming(p, runs[p])
    print("goal: S ratio <= 0.35")
    cl = [p for p in args.cl_presets.split(",") if p]
    if cl:
        print(
            f"closed loop, untrained nets, default merge, <= {args.cl_max_steps} sim steps per "
            "episode, full and streaming alternating (s per episode, split into network, flow, "
            "rendered cameras, Sample assembly and the rest):"
        )
        print(
            f"{'preset':7} {'model':8} {'':6} {'eps':>4} {'plans':>6} {'wall s':>8} {'ratio':>7} "
            f"{'net':>7} {'flow':>6} {'render':>7} {'assem.':>7} {'rest':>6} {'net ms/plan':>11}"
        )
        for p in cl:
            for model, flow in (("student", False), ("teacher", True))[: 1 + args.cl_teacher]:
                recs = bench_closed_loop(p, flow, args.cl_episodes, args.cl_max_steps, args.device)
                print_closed_loop(p, model, recs)
        print("goal: closed-loop ratio <= 0.5")
    mem = [p for p in args.memory_presets.split(",") if p]
    if mem:
        print("training step (student, batch 2, fwd + bwd + Adam), fresh process per preset (MiB):")
        print(f"{'preset':7} {'RSS built':>10} {'peak':>9} {'step +MiB':>10} {'step s':>8}")
        for preset in mem:
            r = memory(preset, args.threads)
            print(
                f"{preset:7} {r['rss_after_build_mb']:10.0f} {r['peak_mb']:9.0f} "
                f"{r['step_mb']:10.0f} {r['step_s']:8.2f}",
                flush=True,
            )
    print(f"load average at the end {tuple(round(x, 2) for x in os.getloadavg())}")


if __name__ == "__main__":
    main()
