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

Beyond the paper and not part of the package: a measured prototype (docs/results.md, "E_m, the
route ahead"; every variant bought plan L2 and lost the closed loop at 32 cars).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch

from inmp.losses.planning import distance_targets
from inmp.model.ego_history import EgoHistoryEnergy
from inmp.model.route_ahead import RouteAheadEnergy
from inmp.model.sampler import insert_ground_truth

KEYS = ("state", "cls", "gt", "gt_valid", "route", "ego_past", "ego_speed")
ACTOR_KEYS = ("actor_state", "actor_valid", "actor_cls")  # the GT actors (E_m's ``stream``)
DET_KEYS = ("det_state", "det_valid", "det_cls")  # the checkpoint's detection nodes


def actor_rows(n, keys: tuple[str, ...] = ACTOR_KEYS) -> dict:
    """The actor nodes of Nodes n (state, valid, cls; node 0, the SDV, dropped) under ``keys``."""
    return dict(zip(keys, (n.state[:, 1:], n.valid[:, 1:], n.cls[:, 1:]), strict=True))


def window_rows(n, batch) -> dict:
    """KEYS and ACTOR_KEYS of a batch and its ``gt_nodes`` n: what ``fit`` reads per window."""
    return {
        "state": n.state[:, 0],
        "cls": n.cls[:, 0],
        "gt": n.gt[:, 0],
        "gt_valid": n.gt_valid[:, 0],
        **actor_rows(n),
        "route": batch.route,
        "ego_past": batch.ego_past,
        "ego_speed": batch.ego_speed,
    }


@torch.no_grad()
def collect(ckpt: str, split: str, out: Path, batch_size: int, detections: bool) -> None:
    """The SDV's node and cheap inputs of every window of ``split`` (a checkpoint's data);
    ``detections``: also the actor nodes of the checkpoint's own detections (a full forward)."""
    from bench_plan_prior import split_datamodule
    from inmp.jobs.checkpoint import load_module

    module, cfg = load_module(ckpt)
    net = module.net.eval()
    dm = split_datamodule(cfg, split, batch_size)
    keys = (*KEYS, *ACTOR_KEYS, *(DET_KEYS if detections else ()), "episode")
    rows: dict[str, list] = {k: [] for k in keys}
    for batch in dm.val_dataloader():
        row = window_rows(net.gt_nodes(batch), batch)
        if detections:
            F_b = net.encode(batch)
            dets = net.detect(*net.heads(F_b, batch.ego_speed), batch.ego_speed)
            row |= actor_rows(net.detection_nodes(batch, dets), DET_KEYS)
        for k, v in row.items():
            rows[k].append(v)
        rows["episode"].append(torch.tensor([int(m["episode"]) for m in batch.meta]))
    d = {k: torch.cat(v) for k, v in rows.items()}
    model = cfg["model"]
    d["meta"] = {"sampler": model["sampler"], "num_past": model["bev"]["num_past"]}
    torch.save(d, out)
    print(f"{len(d['state'])} windows of {len(d['episode'].unique())} episodes -> {out}")


def with_follow_route(sampler: dict, follow: bool) -> dict:
    """A sampler config whose SDV prior follows its route or not (a config without an SDV prior
    of its own gets one only to follow the route)."""
    if not (follow or sampler.get("ego")):
        return sampler
    return {**sampler, "ego": {**(sampler.get("ego") or {}), "follow_route": bool(follow)}}


def _sampler(meta: dict):
    from hydra.utils import instantiate

    return instantiate(meta["sampler"], _convert_="all")


def _inputs(
    terms: dict, cand: torch.Tensor, d: dict, idx: torch.Tensor, actor_keys: tuple[str, ...]
) -> dict:
    """Each fitted term's MLP input over SDV candidates cand [b, K, F, 3] of windows idx; E_m's
    stream / gaps read the actor nodes of ``actor_keys`` (ACTOR_KEYS or DET_KEYS)."""
    em = terms["E_m"]
    actors = tuple(d[k][idx] for k in actor_keys) if em.stream or em.gaps else None
    x = {"E_m": terms["E_m"].inputs(cand, d["route"][idx], d["ego_speed"][idx], actors)}
    if "E_h" in terms:
        x["E_h"] = terms["E_h"].inputs(cand, d["ego_past"][idx], d["ego_speed"][idx])
    return x


def _energy(terms: dict, x: dict, rows: torch.Tensor | slice = slice(None)) -> torch.Tensor:
    """sum of the fitted terms' energies [b, K] on cached inputs x (rows of them)."""
    return sum(terms[k].mlp(v[rows])[..., 0] for k, v in x.items())


def _candidates(sampler, d: dict, idx: torch.Tensor, gen: torch.Generator, training: bool):
    route = d["route"][idx, 0]  # the SDV's reference lane (model.sampler.ego.follow_route)
    cand = sampler.sample(d["state"][idx, None], gen, d["cls"][idx, None], training, route)
    return cand.to(d["state"].dtype)


@torch.no_grad()
def cache(
    terms: dict,
    sampler,
    d: dict,
    draws: int,
    training: bool,
    seed: int,
    T: float = 0.5,
    actor_keys: tuple[str, ...] = ACTOR_KEYS,
) -> dict:
    """The terms' inputs over ``draws`` candidate sets of every window with a GT future, the
    targets (training: the GT inserted, L_P's distance-aware q at temperature T, m) and each
    candidate's L2 @4 s.
    The candidates change every draw as they do every training step, but the features are
    computed once: the MLPs then train on them for many passes at no sampling cost."""
    gen = torch.Generator().manual_seed(seed)
    ok = torch.nonzero(d["gt_valid"]).flatten()
    parts: dict[str, list] = {}
    for _ in range(draws):
        for idx in ok.split(256):
            cand = _candidates(sampler, d, idx, gen, training)
            gt, gv = d["gt"][idx, None], d["gt_valid"][idx, None]
            if training:
                cand, _ = insert_ground_truth(cand, gt, gv)
            row = _inputs(terms, cand[:, 0], d, idx, actor_keys)
            row["q"] = distance_targets(cand, gt, gv, T)[0][:, 0]
            row["fde"] = (cand[:, 0, :, -1, :2] - gt[:, :, -1, :2]).norm(dim=-1)
            for k, v in row.items():
                parts.setdefault(k, []).append(v)
    return {k: torch.cat(v) for k, v in parts.items()}


@torch.no_grad()
def val_l2(terms: dict, x: dict) -> dict[str, float]:
    """Plan L2 @4 s of the argmin of the terms over cached eval-mode candidates (no GT), with
    the sampler's best and a random candidate of the same sets."""
    fde = x["fde"]
    feats = {k: v for k, v in x.items() if k.startswith("E_")}
    pick = _energy(terms, feats).argmin(-1)
    return {
        "argmin": float(fde.gather(1, pick[:, None]).mean()),
        "best": float(fde.min(-1).values.mean()),
        "random": float(fde[:, 0].mean()),
    }


def fit(args: argparse.Namespace) -> None:
    tr, va = torch.load(args.train, weights_only=False), torch.load(args.val, weights_only=False)
    meta = tr["meta"]
    # the SDV's candidates along its route or not, whatever the windows' policy sampled: attach
    # then gives the checkpoint the same
    meta["sampler"] = with_follow_route(meta["sampler"], args.follow_route)
    sampler = _sampler(meta)
    F, dt = sampler.F, sampler.dt
    torch.manual_seed(args.seed)
    terms = {"E_m": RouteAheadEnergy(F, dt, hidden=args.hidden, stream=args.stream, gaps=args.gaps)}
    if args.history:
        terms["E_h"] = EgoHistoryEnergy(F, meta["num_past"], dt, hidden=args.hidden, lateral=False)
    keys = DET_KEYS if args.actors == "det" else ACTOR_KEYS
    xt = cache(terms, sampler, tr, args.draws, True, args.seed, args.T, keys)
    xv = cache(terms, sampler, va, 1, False, args.seed + 1, actor_keys=keys)
    feats = {k: v for k, v in xt.items() if k.startswith("E_")}
    params = [p for t in terms.values() for p in t.parameters()]
    opt = torch.optim.AdamW(params, args.lr, weight_decay=1e-4)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, args.steps)
    gen = torch.Generator().manual_seed(args.seed)
    n = len(xt["q"])
    print(f"fit on {n} candidate sets ({args.draws} per window); at init {val_l2(terms, xv)}")
    for step in range(args.steps):
        rows = torch.randint(n, (args.batch,), generator=gen)
        logp = torch.log_softmax(-_energy(terms, feats, rows), -1)
        loss = -(xt["q"][rows] * logp).sum(-1).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        if step % 250 == 249 or step == args.steps - 1:
            m = val_l2(terms, xv)  # printed only: the last step's weights are kept
            print(f"step {step + 1}: L_P {loss.item():.3f}, val {m}", flush=True)
    state = {k: t.state_dict() for k, t in terms.items()}
    hp = {"hidden": args.hidden, "history": bool(args.history)}
    hp |= {"stream": bool(args.stream), "gaps": bool(args.gaps), "actors": args.actors}
    hp["follow_route"] = bool(args.follow_route)
    torch.save({"terms": state, "hp": hp, "val": m}, args.out)
    print(f"val argmin L2 @4 s {m['argmin']:.3f} m -> {args.out}")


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
    model = ck["hyper_parameters"]["cfg"]["model"]
    hidden = prior["hp"]["hidden"]
    flags = {k: bool(prior["hp"].get(k, False)) for k in ("stream", "gaps")}
    model["route_ahead"] = {**model.get("route_ahead", {}), "hidden": hidden, **flags}
    if prior["hp"]["history"]:
        if model.get("ego_history", {}).get("hidden", 0):
            raise SystemExit(f"attach: {args.ckpt} already has an E_h of its own")
        model["ego_history"] = {**model["ego_history"], "hidden": hidden, "lateral": False}
    # the candidates the terms were fitted on
    model["sampler"] = with_follow_route(model["sampler"], prior["hp"].get("follow_route", False))
    last = "mlp.4"  # zero_energy_mlp's output layer: lambda scales the energy
    for name, sd in prior["terms"].items():
        for k, v in sd.items():
            ck["state_dict"][f"net.{name}.{k}"] = v * args.scale if k.startswith(last) else v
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
