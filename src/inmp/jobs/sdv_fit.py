"""The SDV's cheap energies (E_m: the route ahead, ``inmp.model.route_ahead``; E_h: the speed
history, ``inmp.model.ego_history``) fitted on many passes over labelled windows, and attached
to a trained INMP checkpoint.

Why: INMP-S's learned SDV cost stays at ~4.56 m plan L2 @4 s (training energies) whether its
student trains 500 or 1000 steps, while an MLP on the SDV's status and route reaches 2.82 m
from 3000 steps of batch 256, ~400x the windows the student's 500 steps of batch 4 see
(docs/results.md). E_m and E_h read no camera, so their inputs over the SDV's candidates are
computed once per window (``cache``) and the MLPs train on them for thousands of steps at no
sampling or rendering cost. The targets are L_P's distance-aware q (``loss.p_temperature``)
over training-mode candidate sets with the GT inserted; each step is a cross-entropy of the
softmax of -E over a set. ``attach`` writes a copy of the checkpoint with the fitted terms in
its net (times lambda); ``inmp.evaluate ckpt=...`` then evaluates it as any other.

Windows: the dicts of ``collect`` (the checkpoint's own data split: the SDV's node, route,
past, speed, GT actors and, with ``detections``, the actor nodes of its own detections) and of
``inmp.closed_loop.dagger`` (the SDV's closed-loop states, labelled by the expert).
Beyond the paper (which trains every energy jointly on its logged windows).
"""

from __future__ import annotations

import torch

from inmp.closed_loop.dagger import ACTOR_KEYS, DET_KEYS, KEYS, actor_rows, window_rows
from inmp.jobs.sdv_config import FitConfig
from inmp.losses.planning import distance_targets
from inmp.model.ego_history import EgoHistoryEnergy
from inmp.model.route_ahead import RouteAheadEnergy
from inmp.model.sampler import insert_ground_truth

LAST = "mlp.4"  # zero_energy_mlp's output layer: lambda scales the energy


@torch.no_grad()
def collect(module, dm, detections: bool) -> dict:
    """The SDV's node and cheap inputs of every window of ``dm``'s val loader (KEYS, ACTOR_KEYS,
    ``episode``); ``detections``: also DET_KEYS, the actor nodes of the module's own
    detections (a full forward per batch)."""
    net = module.net.eval()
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
    return {k: torch.cat(v) for k, v in rows.items()}


def windows_meta(cfg: dict) -> dict:
    """What windows must agree on to be fitted together: a checkpoint config's sampler, past."""
    model = cfg["model"]
    return {"sampler": model["sampler"], "num_past": model["bev"]["num_past"]}


def with_follow_route(sampler: dict, follow: bool) -> dict:
    """A sampler config whose SDV prior follows its route or not (a config without an SDV prior
    of its own gets one only to follow the route)."""
    if not (follow or sampler.get("ego")):
        return sampler
    return {**sampler, "ego": {**(sampler.get("ego") or {}), "follow_route": bool(follow)}}


def make_terms(fc: FitConfig, F: int, dt: float, num_past: int) -> dict:
    """Fresh E_m (and E_h) of the fit's inputs (zero energy at init)."""
    terms = {"E_m": RouteAheadEnergy(F, dt, hidden=fc.hidden, stream=fc.stream, gaps=fc.gaps)}
    if fc.history:
        terms["E_h"] = EgoHistoryEnergy(F, num_past, dt, hidden=fc.hidden, lateral=False)
    return terms


def _inputs(
    terms: dict, cand: torch.Tensor, d: dict, idx: torch.Tensor, actor_keys: tuple[str, ...]
) -> dict:
    """Each term's MLP input over SDV candidates cand [b, K, F, 3] of windows idx; E_m's stream /
    gaps read the actor nodes of ``actor_keys`` (ACTOR_KEYS or DET_KEYS)."""
    em = terms["E_m"]
    actors = tuple(d[k][idx] for k in actor_keys) if em.stream or em.gaps else None
    x = {"E_m": em.inputs(cand, d["route"][idx], d["ego_speed"][idx], actors)}
    if "E_h" in terms:
        x["E_h"] = terms["E_h"].inputs(cand, d["ego_past"][idx], d["ego_speed"][idx])
    return x


def energy(terms: dict, x: dict, rows: torch.Tensor | slice = slice(None)) -> torch.Tensor:
    """Sum of the terms' energies [b, K] on cached inputs x (rows of them)."""
    return sum(terms[k].mlp(v[rows])[..., 0] for k, v in x.items() if k.startswith("E_"))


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
    targets q (training: the GT inserted, L_P's distance-aware q at temperature T, m) [n, K]
    and each candidate's L2 @4 s ``fde`` [n, K]. The candidates change every draw as they do
    every training step; the features are computed once."""
    gen = torch.Generator().manual_seed(seed)
    ok = torch.nonzero(d["gt_valid"]).flatten()
    parts: dict[str, list] = {}
    for _ in range(draws):
        for idx in ok.split(256):
            route = d["route"][idx, 0]  # the SDV's reference lane (follow_route)
            cand = sampler.sample(d["state"][idx, None], gen, d["cls"][idx, None], training, route)
            cand = cand.to(d["state"].dtype)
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
    """Plan L2 @4 s of the terms' argmin over cached eval-mode candidates (no GT), with the
    sampler's best and a random candidate of the same sets."""
    fde = x["fde"]
    pick = energy(terms, x).argmin(-1)
    return {
        "argmin": float(fde.gather(1, pick[:, None]).mean()),
        "best": float(fde.min(-1).values.mean()),
        "random": float(fde[:, 0].mean()),
    }


def fit(fc: FitConfig, train: dict, val: dict | None, log=print) -> dict:
    """E_m (+ E_h) fitted on ``train`` windows; the prior dict ``attach`` reads: {"terms": state
    dicts, "hp": what they read, "val": ``val_l2`` on ``val`` (None without val windows)}."""
    from hydra.utils import instantiate

    meta = dict(train["meta"])
    # the SDV's candidates along its route or not, whatever the windows' policy sampled:
    # attach then gives the checkpoint the same
    meta["sampler"] = with_follow_route(meta["sampler"], fc.follow_route)
    sampler = instantiate(meta["sampler"], _convert_="all")
    torch.manual_seed(fc.seed)
    terms = make_terms(fc, sampler.F, sampler.dt, meta["num_past"])
    keys = DET_KEYS if fc.actors == "det" else ACTOR_KEYS
    xt = cache(terms, sampler, train, fc.draws, True, fc.seed, fc.T, keys)
    xv = cache(terms, sampler, val, 1, False, fc.seed + 1, actor_keys=keys) if val else None
    feats = {k: v for k, v in xt.items() if k.startswith("E_")}
    params = [p for t in terms.values() for p in t.parameters()]
    opt = torch.optim.AdamW(params, fc.lr, weight_decay=1e-4)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, fc.steps)
    gen = torch.Generator().manual_seed(fc.seed)
    n = len(xt["q"])
    log(f"fit on {n} candidate sets ({fc.draws} per window)")
    for step in range(fc.steps):
        rows = torch.randint(n, (fc.batch,), generator=gen)
        logp = torch.log_softmax(-energy(terms, feats, rows), -1)
        loss = -(xt["q"][rows] * logp).sum(-1).mean()
        if not torch.isfinite(loss):
            raise FloatingPointError(f"fit: L_P is {loss.item()} at step {step}")
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        if (step + 1) % fc.log_every == 0 or step == fc.steps - 1:
            m = val_l2(terms, xv) if xv else {}
            log(f"step {step + 1}: L_P {loss.item():.3f}, val {m}")
    hp = {"hidden": fc.hidden, "history": fc.history, "stream": fc.stream, "gaps": fc.gaps}
    hp |= {"actors": fc.actors, "follow_route": fc.follow_route}
    state = {k: t.state_dict() for k, t in terms.items()}
    return {"terms": state, "hp": hp, "val": val_l2(terms, xv) if xv else None}


def attach(ck: dict, prior: dict, scale: float) -> dict:
    """Checkpoint dict ``ck`` (torch.load of a Lightning checkpoint) with the prior's terms in its
    net, their energy times ``scale`` (lambda), and the config they read; ``ck`` is changed."""
    model = ck["hyper_parameters"]["cfg"]["model"]
    hp = prior["hp"]
    flags = {k: bool(hp.get(k, False)) for k in ("stream", "gaps")}
    model["route_ahead"] = {**model.get("route_ahead", {}), "hidden": hp["hidden"], **flags}
    if hp["history"]:
        if model.get("ego_history", {}).get("hidden", 0):
            raise ValueError("the checkpoint already has an E_h of its own (model.ego_history)")
        model["ego_history"] = {**model["ego_history"], "hidden": hp["hidden"], "lateral": False}
    # the candidates the terms were fitted on
    model["sampler"] = with_follow_route(model["sampler"], hp.get("follow_route", False))
    for name, sd in prior["terms"].items():
        for k, v in sd.items():
            ck["state_dict"][f"net.{name}.{k}"] = v * scale if k.startswith(LAST) else v
    return ck
