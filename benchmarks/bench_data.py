"""Throughput and disk cost of the synthetic data pipeline.

For each data config (default: synthetic_tiny and synthetic) into a fresh temporary cache:
episode generation (episodes/s and samples/s, a sample = one window; frames are shared by up
to 5 windows), backward-flow cost per sample, dataset read speed with flow off / on, and
dataset size on disk per 1000 samples. Goal: >= 20 samples/s generated at 128x352, flow off,
on 2 cores.

    python benchmarks/bench_data.py [--configs synthetic_tiny synthetic] [--episodes 6] \
        [--workers 2]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import cv2
import torch
from hydra import compose, initialize_config_dir
from hydra.utils import instantiate

from inmp.data.datamodule import DATASET_BUILDERS
from inmp.data.flow import FlowStore

CONF = Path(__file__).resolve().parents[1] / "conf"


def bench(config: str, episodes: int, workers: int, reads: int) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        with initialize_config_dir(str(CONF), version_base=None):
            cfg = compose(
                None,
                overrides=[
                    f"+data={config}",
                    f"+paths.cache_dir={tmp}",
                    f"data.synthetic.splits={{train:[0,{episodes}]}}",
                    f"data.synthetic.gen_workers={workers}",
                ],
            )
        dm = instantiate(cfg.data)
        store = dm.episode_store()
        seeds = list(range(episodes))
        t = time.perf_counter()
        store.ensure(seeds[:2], 1)  # in this process: the per-core rate, no pool start-up
        t_one = (time.perf_counter() - t) / 2
        t = time.perf_counter()
        store.ensure(seeds, workers)  # the rest in a spawn pool, start-up included
        t_pool = time.perf_counter() - t
        plain = DATASET_BUILDERS["synthetic"](dm, "train")
        n = len(plain)
        ep_bytes = store.disk_bytes(seeds)

        flow = FlowStore(store, dm.flow_preset)
        t = time.perf_counter()
        flow.ensure(seeds, 1)
        t_flow = time.perf_counter() - t
        flow_bytes = sum(flow.path(s).stat().st_size for s in seeds)

        def read_rate(ds) -> float:
            k = min(reads, len(ds))
            ds[0]
            t0 = time.perf_counter()
            for i in range(k):
                ds[(i * 7919) % len(ds)]  # scattered, as a shuffled loader reads
            return k / (time.perf_counter() - t0)

        dm.flow = True
        with_flow = DATASET_BUILDERS["synthetic"](dm, "train")
        r_off, r_on = read_rate(plain), read_rate(with_flow)
        h, w = cfg.data.image_size
        print(
            f"\n== {config}: {h}x{w} images, grid {plain.grid.shape}, "
            f"{episodes} episodes, {n} samples, {workers} workers"
        )
        per_ep = n / episodes
        print(
            f"generation : {1 / t_one:6.2f} episodes/s  {per_ep / t_one:7.2f} samples/s per core "
            f"(in-process); pool of {workers}: {(episodes - 2) * per_ep / t_pool:7.2f} samples/s "
            f"incl. start-up ({t_pool:.1f} s)"
        )
        print(
            f"flow ({dm.flow_preset}): {1e3 * t_flow / n:6.1f} ms/sample  ({t_flow:.1f} s for "
            f"{episodes} episodes, {t_flow / (t_one * episodes):.2f}x generation time)"
        )
        print(
            f"reading    : {r_off:6.1f} samples/s flow off, {r_on:6.1f} samples/s flow on "
            "(1 process, 1 thread)"
        )
        print(
            f"disk       : {ep_bytes / n * 1000 / 2**20:7.1f} MiB per 1000 samples (episodes), "
            f"+ {flow_bytes / n * 1000 / 2**20:.1f} MiB flow; "
            f"{ep_bytes / episodes / 2**20:.2f} MiB/episode"
        )


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--configs", nargs="+", default=["synthetic_tiny", "synthetic"])
    ap.add_argument("--episodes", type=int, default=6)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--reads", type=int, default=60)
    args = ap.parse_args()
    torch.set_num_threads(1)  # as in a DataLoader worker / a generation process
    cv2.setNumThreads(1)
    for c in args.configs:
        bench(c, args.episodes, args.workers, args.reads)


if __name__ == "__main__":
    main()
