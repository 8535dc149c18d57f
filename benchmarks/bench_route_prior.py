"""The SDV's cheap energies (E_m: the route ahead, E_h: the speed history) pretrained on many
passes over the train windows, then attached to a trained INMP checkpoint.

Why: INMP-S's learned SDV cost is stuck at ~4.56 m plan L2 @4 s (training energies) whether the
student trains 500 or 1000 steps (docs/results.md), while an MLP on the SDV's status and route
reaches 2.82 m from 3000 steps of batch 256, i.e. ~400x the windows the student's 500 steps of
batch 4 see. E_m and E_h read no camera: their inputs (candidates, route, past poses, speed)
cost nothing to load next to F_b, so they can be fitted on the same 1792 train windows for as
many passes as the ceiling MLPs were. Unlike the regression prior E_q (``bench_plan_prior.py``:
w_q x the distance to one predicted path, which overrode E_s and E_r in dense traffic), a
pretrained energy is a calibrated log-likelihood over the SDV's own candidates, expected to be
flat where the route and speed do not tell (the merge's brake-or-go) and to leave the decision
there to E_a and E_s (measured: it is not; docs/results.md).

``collect`` runs a checkpoint's datamodule over a split and keeps the SDV's node (state, class,
GT future) with the route, past poses and speed of every window and its GT actor nodes (.pt;
``--detections``: also the actor nodes of the checkpoint's own detections, a full forward per
window, which ``fit --actors det`` reads as E_m does at inference).
``fit`` trains E_m (``--stream``: reading the main lane's traffic from those GT actors; at
inference it reads the checkpoint's own actor nodes, i.e. its detections) and (``--history``)
E_h on ``collect``'s train windows with L_P's distance-aware targets (``loss.p_temperature``):
the MLP inputs of ``--draws`` training-mode candidate sets per window (the GT inserted) are
computed once, then 3000 AdamW steps of batch 256 pass over them; it prints the argmin's L2 @4 s
on eval-mode candidates of the val windows beside the sampler's best and a random candidate,
and keeps the last step's weights. ``attach`` writes a copy of a checkpoint with the fitted
terms in its net (``--scale`` lambda multiplies them) and its config, which ``inmp.evaluate
ckpt=...`` then evaluates as any other:

    python benchmarks/bench_route_prior.py collect --ckpt RUN/checkpoints/last.ckpt --out tr.pt
    python benchmarks/bench_route_prior.py collect --ckpt ... --split val --out va.pt
    python benchmarks/bench_route_prior.py fit --train tr.pt --val va.pt --history --out em.pt
    python benchmarks/bench_route_prior.py attach --ckpt ... --prior em.pt --out run_em.ckpt

The fit, the windows and the attach are the package's (``inmp.jobs.sdv_fit``, which the
training job's ``sdv_prior`` stage runs after a student); this is their command line over window
files (docs/results.md, "E_m, the route ahead" and the sections after it).
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

import torch

from inmp.jobs import sdv_fit
from inmp.jobs.sdv_config import FitConfig


def collect(ckpt: str, split: str, out: Path, batch_size: int, detections: bool) -> None:
    """The SDV's node and cheap inputs of every window of ``split`` (a checkpoint's data);
    ``detections``: also the actor nodes of the checkpoint's own detections (a full forward)."""
    from inmp.jobs.checkpoint import load_module
    from inmp.jobs.sdv_prior import split_datamodule

    module, cfg = load_module(ckpt)
    d = sdv_fit.collect(module, split_datamodule(cfg, split, batch_size), detections)
    d["meta"] = sdv_fit.windows_meta(cfg)
    torch.save(d, out)
    print(f"{len(d['state'])} windows of {len(d['episode'].unique())} episodes -> {out}")


def fit(args: argparse.Namespace) -> None:
    tr, va = torch.load(args.train, weights_only=False), torch.load(args.val, weights_only=False)
    names = [f.name for f in dataclasses.fields(FitConfig) if f.name != "log_every"]
    fc = FitConfig(**{k: getattr(args, k) for k in names}, log_every=250)
    prior = sdv_fit.fit(fc, tr, va, log=lambda m: print(m, flush=True))
    torch.save(prior, args.out)
    print(f"val argmin L2 @4 s {prior['val']['argmin']:.3f} m -> {args.out}")


def ensemble(args: argparse.Namespace) -> None:
    """Several fits of the same terms (other ``--seed``) as one: each MLP of width h becomes a
    block of one of width n h (block-diagonal hidden layer, the output layer's weights / n), so
    the energy is exactly the fits' mean and ``attach`` takes it as any prior."""
    priors = [torch.load(p, weights_only=False) for p in args.parts]
    hp = {k: v for k, v in priors[0]["hp"].items() if k != "hidden"}
    if any({k: v for k, v in p["hp"].items() if k != "hidden"} != hp for p in priors):
        raise SystemExit(f"ensemble: {args.parts} are fits of different terms or inputs")
    n, terms = len(priors), {}
    for name in priors[0]["terms"]:
        sds = [p["terms"][name] for p in priors]
        terms[name] = {
            "mlp.0.weight": torch.cat([sd["mlp.0.weight"] for sd in sds]),
            "mlp.0.bias": torch.cat([sd["mlp.0.bias"] for sd in sds]),
            "mlp.2.weight": torch.block_diag(*[sd["mlp.2.weight"] for sd in sds]),
            "mlp.2.bias": torch.cat([sd["mlp.2.bias"] for sd in sds]),
            "mlp.4.weight": torch.cat([sd["mlp.4.weight"] for sd in sds], 1) / n,
            "mlp.4.bias": sum(sd["mlp.4.bias"] for sd in sds) / n,
        }
    hidden = sum(p["hp"]["hidden"] for p in priors)
    torch.save({"terms": terms, "hp": {**hp, "hidden": hidden}, "parts": args.parts}, args.out)
    print(f"{n} fits -> hidden {hidden} in {args.out}")


def attach(args: argparse.Namespace) -> None:
    """A copy of ``--ckpt`` whose net has the fitted E_m (and E_h) times ``--scale``."""
    ck = torch.load(args.ckpt, weights_only=False, map_location="cpu")
    prior = torch.load(args.prior, weights_only=False)
    try:
        sdv_fit.attach(ck, prior, args.scale)
    except ValueError as err:
        raise SystemExit(f"attach: {args.ckpt}: {err}") from None
    torch.save(ck, args.out)
    print(f"{args.ckpt} + {sorted(prior['terms'])} x {args.scale} -> {args.out}")


def main() -> None:
    ap = argparse.ArgumentParser()
    sub = ap.add_subparsers(dest="cmd", required=True)
    c = sub.add_parser("collect")
    c.add_argument("--ckpt", required=True)
    c.add_argument("--split", default="train", choices=("train", "val", "test"))
    c.add_argument("--out", required=True)
    c.add_argument("--batch-size", type=int, default=8)
    c.add_argument("--detections", action="store_true", help="also the detection nodes")
    f = sub.add_parser("fit")
    f.add_argument("--train", required=True)
    f.add_argument("--val", required=True)
    f.add_argument("--out", required=True)
    f.add_argument("--history", action="store_true", help="also E_h on the speed history")
    f.add_argument("--stream", action="store_true", help="E_m reads the main lane's traffic")
    f.add_argument("--gaps", action="store_true", help="E_m reads each candidate's gap")
    f.add_argument("--actors", default="gt", choices=("gt", "det"), help="what E_m reads")
    f.add_argument("--hidden", type=int, default=64)
    f.add_argument("--steps", type=int, default=3000)
    f.add_argument("--batch", type=int, default=256)
    f.add_argument("--lr", type=float, default=1e-3)
    f.add_argument("--T", type=float, default=0.5, help="loss.p_temperature (m)")
    f.add_argument("--seed", type=int, default=0)
    f.add_argument("--draws", type=int, default=8, help="candidate sets per train window")
    f.add_argument(
        "--follow-route", action="store_true", help="model.sampler.ego.follow_route candidates"
    )
    e = sub.add_parser("ensemble")
    e.add_argument("parts", nargs="+")
    e.add_argument("--out", required=True)
    a = sub.add_parser("attach")
    a.add_argument("--ckpt", required=True)
    a.add_argument("--prior", required=True)
    a.add_argument("--out", required=True)
    a.add_argument("--scale", type=float, default=1.0)
    args = ap.parse_args()
    torch.set_num_threads(2)
    {
        "collect": lambda: collect(
            args.ckpt, args.split, Path(args.out), args.batch_size, args.detections
        ),
        "fit": lambda: fit(args),
        "ensemble": lambda: ensemble(args),
        "attach": lambda: attach(args),
    }[args.cmd]()


if __name__ == "__main__":
    main()
