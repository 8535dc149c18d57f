"""Where a training step of the main job goes, and what skipping f_I's conditionals saves.

Builds the cpu preset's modules on real batches of the embedded world (the main job's data
config) and times, side by side in one process (median of --reps steps after a warm-up):

- forward + backward of a teacher-forced training step, with ``need_choice`` on (f_I's K
  clamped LBP runs, what L_DP needs) and off (f_NI: the losses are identical, checked here);
- the conditionals alone with and without autograd (they never feed a gradient);
- one validation step (loss forward, inference forward, GT-actor planner);
- the same training step with the encoders in channels_last memory format (``model.bev.
  channels_last``), on a copy of the same weights (and the largest difference of the losses).

    python benchmarks/bench_train_step.py [--reps 5] [--threads 2]
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

from inmp.jobs.config import conf_dir
from inmp.lit.modules import InmpModule
from inmp.model.lbp import conditional_marginals
from inmp.report.notebook import validation_batch


def timed(fn, reps: int) -> float:
    fn()
    ts = []
    for _ in range(reps):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return statistics.median(ts) * 1e3


def timed_pair(a, b, reps: int) -> tuple[float, float]:
    """Median ms of a and b, run alternately (a shared machine's load then hits both alike)."""
    a(), b()
    ta, tb = [], []
    for _ in range(reps):
        for fn, ts in ((a, ta), (b, tb)):
            t = time.perf_counter()
            fn()
            ts.append(time.perf_counter() - t)
    return statistics.median(ta) * 1e3, statistics.median(tb) * 1e3


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--batch", type=int, default=4)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    with initialize_config_dir(str(conf_dir()), version_base=None):
        cfg = compose(
            "train",
            overrides=["experiment=inmp_s_nd", "hydra.run.dir=/tmp/bench"],
            return_hydra_config=True,
        )
    # resolved in the full config: data interpolates model.bev (past, image size, grid)
    data = OmegaConf.to_container(cfg.data, resolve=True)
    _, batch = validation_batch(data, size=args.batch)
    mcfg = {
        k: OmegaConf.to_container(cfg[k], resolve=True)
        for k in ("model", "planner", "loss", "optim", "trainer")
    }
    mcfg["seed"] = int(cfg.seed)
    module = InmpModule(mcfg)
    module.train()
    mcfg_cl = {
        **mcfg,
        "model": {
            **mcfg["model"],
            "bev": {**mcfg["model"]["bev"], "channels_last": True},
        },
    }
    module_cl = InmpModule(mcfg_cl)
    module_cl.load_state_dict(module.state_dict())
    module_cl.train()

    def step(choice: bool, module=module):
        def run():
            module.zero_grad()
            nodes = module.net.gt_nodes(batch)
            cand, U = module.net.candidates(
                nodes, module._generator(batch, train=True), with_gt=False, route=batch.route
            )
            out = module.net(
                batch, nodes=nodes, cand=cand, U_mask=U, run_detection=False, need_choice=choice
            )
            terms, _ = module.supervised(out, batch)
            module.total(terms).backward()
            return terms

        return run

    t_on, t_off = timed_pair(step(True), step(False), args.reps)
    same = all(torch.equal(a, b) for a, b in zip(step(True)().values(), step(False)().values()))
    t_off2, t_cl = timed_pair(step(False), step(False, module_cl), args.reps)
    d_cl = max(
        abs(float(a) - float(b))
        for a, b in zip(step(False)().values(), step(False, module_cl)().values())
    )

    with torch.no_grad():
        nodes = module.net.gt_nodes(batch)
        gens = module._generator(batch, train=True)
        cand, _ = module.net.candidates(nodes, gens, with_gt=False, route=batch.route)
        out = module.net(batch, nodes=nodes, cand=cand, run_detection=False, need_choice=False)
    unary = out.E_a.detach().clone().requires_grad_(True)
    E_s, valid = out.E_s.detach(), nodes.valid

    def cond(grad: bool):
        def run():
            with torch.set_grad_enabled(grad):
                c = conditional_marginals(unary, E_s, valid, 5, 0.5, None, "clamped")
                if grad:
                    c.sum().backward()

        return run

    t_cg, t_cn = timed_pair(cond(True), cond(False), args.reps)
    module.eval()
    with torch.no_grad():
        t_val = timed(lambda: module.validation_step(batch, 0), max(args.reps // 2, 1))
    module.val_metrics.reset()
    K = module.net.sampler.K
    print(f"cpu preset, batch {args.batch}, K = {K}, {torch.get_num_threads()} threads")
    print(f"train step, need_choice on (f_I conditionals)  {t_on:8.1f} ms")
    print(
        f"train step, need_choice off (f_NI)             {t_off:8.1f} ms  ratio {t_off / t_on:.2f}"
        f"  (losses identical: {same})"
    )
    print(
        f"train step, need_choice off, channels_last     {t_cl:8.1f} ms  ratio {t_cl / t_off2:.2f}"
        f"  (max loss difference {d_cl:.1e})"
    )
    print(f"conditionals + backward                         {t_cg:8.1f} ms")
    print(
        f"conditionals, no autograd                       {t_cn:8.1f} ms  ratio {t_cn / t_cg:.2f}"
    )
    print(
        f"validation step (3 forwards)                    {t_val:8.1f} ms  "
        f"= {t_val / t_on:.2f} train steps"
    )


if __name__ == "__main__":
    main()
