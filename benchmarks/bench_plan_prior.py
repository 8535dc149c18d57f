"""A state-only plan prior on a trained INMP checkpoint: does what reaches plan L2 <= 3 m from
exact state (``bench_plan_ceiling.py``) survive the closed loop?

The prior tau_hat is the ceiling benchmark's unimodal MLP of one information set, ``ego`` (the
SDV's past 5 poses, speed, command and route) or ``nodes`` (+ the 8 nearest actors' present
state), fitted to the expert's future on the episodes of its feature cache. In eval mode the
SDV's unary gets

    E_q(tau_0) = w_q * mean_t || tau_0(t) - tau_hat(t) ||      (beside E_g, as E_r is)

so f_I / f_NI still choose among the sampler's candidates (``--trust`` delta instead adds
nothing to the cost: tau_0* is the candidate nearest tau_hat among those whose f_I lies within
delta of the least, ``--safe-eps`` also bounds their expected E_s by the argmin's; a closed
loop's padded start keeps the argmin); at ``nodes`` the prior reads the
planner's own actor nodes (the detections, or the GT agents with ``perception=gt``). No weight
of the checkpoint changes. An episode's first 2 s have no past: the missing poses repeat the
first one in the closed-loop observer, and the prior sees them extrapolated backwards at the
present speed instead (it was never trained on a standing past at speed; without this every
episode of a 40-episode check left the road within 3 s).

Beyond the paper and not part of the package: a measured prototype (docs/results.md, "Plan
L2 ceilings from exact state, and a state-only plan prior on Z"). ``fit`` writes the prior
(or ``--prior`` names a planner checkpoint, ``*.ckpt``: tau_hat is then its plan, e.g. the
converged ``experiment=ego_mlp baseline.route=true``'s);
``eval`` runs ``inmp.evaluate`` with it, in this process and in its spawn workers (they
re-import this module, whose top level installs the hook from the environment):

    python benchmarks/bench_plan_ceiling.py --more 720          # the feature cache
    python benchmarks/bench_plan_prior.py fit --arm ego --episodes 80 --out prior_ego.pt
    python benchmarks/bench_plan_prior.py eval --prior prior_ego.pt --weight 3 -- \\
        ckpt=RUN eval=closed_loop inference.drivable_margin=0.95

A ``nodes`` prior fitted on the student's own detections instead of exact states (``record``
runs the checkpoint over a split's windows and keeps what the prior reads there, its actor
nodes, with the expert's future; docs/results.md, "Main job AD"):

    python benchmarks/bench_plan_prior.py record --ckpt RUN/checkpoints/last.ckpt --out train.npz
    python benchmarks/bench_plan_prior.py record --ckpt ... --split val --out val.npz
    python benchmarks/bench_plan_prior.py fit --features train.npz --val-features val.npz \\
        --out prior_det.pt
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as Fn

sys.path.insert(0, str(Path(__file__).parent))
import bench_plan_ceiling as ceiling  # noqa: E402
from inmp.jobs.sdv_prior import split_datamodule  # noqa: E402
from inmp.lit.baselines import padded_frames  # noqa: E402
from inmp.model.baselines import extrapolate_padded_past  # noqa: E402
from inmp.model.planner import PlanOutput, point_predictions  # noqa: E402

ENV_PRIOR, ENV_WEIGHT, ENV_TRUST = (
    "INMP_PLAN_PRIOR",
    "INMP_PLAN_PRIOR_WEIGHT",
    "INMP_PLAN_PRIOR_TRUST",
)
ENV_SAFE = "INMP_PLAN_PRIOR_SAFE"
EGO_DIM = 79


def ego_features(batch) -> torch.Tensor:
    """A Batch -> [B, 79], equal to ``bench_plan_ceiling.window_features``'s ego features."""
    speed = batch.ego_speed.float()
    padded = padded_frames(batch.meta, batch.batch_size)
    p = extrapolate_padded_past(batch.ego_past.float(), speed, padded, 0.5)
    r = batch.route.float()[:, :, ::4]
    B = p.shape[0]
    return torch.cat(
        [
            p[..., 0] / 20.0,
            p[..., 1] / 5.0,
            p[..., 2] / 0.2,
            speed.view(B, 1) / 20.0,
            Fn.one_hot(batch.command.long(), 3).float(),
            r[..., 0].reshape(B, -1) / 100.0,
            r[..., 1].reshape(B, -1) / 10.0,
        ],
        1,
    )


def node_features(state: torch.Tensor, valid: torch.Tensor, cls: torch.Tensor) -> torch.Tensor:
    """Actor nodes state [B, N, 4] (x, y, yaw, speed), valid / cls [B, N] (nearest first) ->
    [B, AGENTS * 15], the ``nodes`` arm's agent slots (present state only)."""
    B, N = valid.shape
    k = min(ceiling.NODES, N)
    x, y, yaw, v = state[:, :k].float().unbind(-1)
    out = state.new_zeros(B, ceiling.AGENTS, 15).float()
    out[:, :k, :6] = torch.stack(
        [
            x / 32,
            y / 32,
            torch.cos(yaw),
            torch.sin(yaw),
            v * torch.cos(yaw) / 20,
            v * torch.sin(yaw) / 20,
        ],
        -1,
    )
    out[:, :k, ceiling.IS_VEHICLE] = (cls[:, :k] == ceiling.VEHICLE).float()
    out[:, :k, ceiling.VALID] = 1.0
    out[:, :k] *= valid[:, :k, None].float()
    return out.reshape(B, -1)


def watch_nodes(net, seen: dict) -> None:
    """Keep the planner's actor nodes of each forward in ``seen``: ``state`` [B, 1 + N, 4]
    (E_a's input), ``valid`` / ``cls`` [B, 1 + N] (E_s's); node 0 is the SDV."""

    def on_state(mod, args) -> None:  # E_a(F_b, cand, state)
        seen["state"] = args[2]

    def on_nodes(mod, args) -> None:  # E_s(cand, size, valid, cls, ...)
        seen["valid"], seen["cls"] = args[2], args[3]

    net.E_a.register_forward_pre_hook(on_state)
    net.E_s.register_forward_pre_hook(on_nodes)


def nodes_features(batch, seen: dict) -> torch.Tensor:
    """The ``nodes`` prior's input [B, 79 + AGENTS * 15]: ego features + the actor nodes
    ``watch_nodes`` kept of the forward on ``batch``."""
    nodes = (seen["state"][:, 1:], seen["valid"][:, 1:], seen["cls"][:, 1:])
    return torch.cat([ego_features(batch), node_features(*nodes)], 1)


def trust_region_choice(
    cost: torch.Tensor,
    d: torch.Tensor,
    argmin: torch.Tensor,
    trust: float,
    keep: torch.Tensor,
    safe: torch.Tensor | None = None,
    safe_eps: float | None = None,
) -> torch.Tensor:
    """cost, d [B, K] (the planner's cost and each candidate's distance to tau_hat), argmin [B]
    (its own choice), keep [B] bool (rows that keep it) -> [B] int64: the candidate nearest
    tau_hat among those whose cost lies within ``trust`` of the least and, with ``safe`` [B, K]
    (each candidate's expected E_s), whose expected E_s exceeds the argmin's by <= ``safe_eps``."""
    ok = cost <= cost.min(-1, keepdim=True).values + trust
    if safe is not None:
        ok = ok & (safe <= safe.gather(1, argmin[:, None]) + (safe_eps or 0.0))
    ego = torch.where(ok, d.to(cost.dtype), torch.inf).argmin(-1)
    return torch.where(keep, argmin, ego)


def install(path: str, weight: float, trust: float = 0.0) -> None:
    """Add E_q to every InmpNet's E_g output in eval mode (forward hooks; see the docstring).
    ``trust`` > 0 adds nothing to the cost: tau_0* is instead the candidate nearest tau_hat
    among those whose cost lies within ``trust`` of the least (a trust region of the planner's
    own cost; the marginals and the cost are INMP's)."""
    import inmp.model.inmp as inmp_net

    if path.endswith(".ckpt"):  # a trained planner's plan, e.g. experiment=ego_mlp's
        from inmp.jobs.checkpoint import load_module

        planner, with_nodes = load_module(path)[0].eval(), False
    else:
        state = torch.load(path)
        d_in = state["net.0.weight"].shape[1]
        with_nodes, planner = d_in != EGO_DIM, None
        prior = ceiling.Policy(d_in, 1)
        prior.load_state_dict(state)
        prior.eval()
    seen: dict = {}
    forward = inmp_net.InmpNet.forward
    safe_eps = float(os.environ[ENV_SAFE]) if os.environ.get(ENV_SAFE) else None

    def on_goal(mod, args, E_g: torch.Tensor) -> torch.Tensor:  # E_g(cand[:, 0], route)
        if mod.training:
            return E_g
        with torch.no_grad():
            if planner is not None:
                tau = planner.plan(seen["batch"].to("cpu"))["ego_plan"][..., :2].to(E_g.device)
            else:
                batch = seen["batch"]
                f = nodes_features(batch, seen) if with_nodes else ego_features(batch)
                tau = prior(f.cpu())[0][:, 0].to(E_g.device)
        d = (args[0][..., :2] - tau[:, None]).norm(dim=-1).mean(-1)
        if trust > 0:  # the cost stays INMP's; ``trusted`` reads d
            seen["d"] = d
            return E_g
        return E_g + weight * d.to(E_g.dtype)

    plan = inmp_net.plan

    def trusted(E_a, E_s, E_g, valid, **kw):
        out = plan(E_a, E_s, E_g, valid, **kw)
        d = seen.pop("d", None)
        if d is None:
            return out
        B = out.cost.shape[0]
        safe = None
        if safe_eps is not None:
            p = out.conditionals if out.conditionals is not None else out.marginals[:, None, 1:]
            safe = (p * E_s[:, 0, 1:].transpose(1, 2)).sum((-1, -2))
        # the prior never saw a past that the closed loop's first 2 s pad (off road at ~4 s)
        keep = padded_frames(seen["batch"].meta, B).to(d.device) > 0
        ego = trust_region_choice(out.cost, d, out.ego_index, trust, keep, safe, safe_eps)
        if out.conditionals is None:  # f_NI: the predictions do not depend on tau_0*
            chosen = torch.cat([ego[:, None], out.predictions], 1)
            return PlanOutput(**{**out.__dict__, "ego_index": ego, "chosen": chosen})
        probs = out.conditionals[torch.arange(B), ego]
        pred = point_predictions(probs, valid, kw.get("prediction_mbr", 0.0), kw.get("cand"))
        return PlanOutput(
            **{
                **out.__dict__,
                "ego_index": ego,
                "prediction_probs": probs,
                "predictions": pred,
                "chosen": torch.cat([ego[:, None], pred], 1),
            }
        )

    if trust > 0:
        inmp_net.plan = trusted

    def hooked(self, batch, *a, **k):
        if not getattr(self, "_plan_prior", False):
            watch_nodes(self, seen)
            self.E_g.register_forward_hook(on_goal)
            self._plan_prior = True
        seen["batch"] = batch
        return forward(self, batch, *a, **k)

    inmp_net.InmpNet.forward = hooked


def fit_prior(arm: str, episodes: int, cache: Path, out: Path, steps: int, seed: int) -> None:
    """Fit the ``arm`` prior on train seeds [0, episodes) of the cache; print its val L2 @4 s."""
    d = ceiling.load({}, list(range(episodes)), cache, 1)
    x, y = ceiling.arm_inputs(d["ego"], d["agents"], arm), d["target"]
    net = ceiling.fit(x, y, np.isin(d["episode"], np.unique(d["episode"])[::10]), 1, steps, seed)
    torch.save(net.state_dict(), out)
    v = ceiling.load({}, ceiling.split_seeds(ceiling.synthetic_config()["splits"], "val"), cache, 1)
    l2 = ceiling.evaluate(net, ceiling.arm_inputs(v["ego"], v["agents"], arm), v["target"])[0]
    print(f"{arm} prior, {episodes} episodes: val plan L2 @4 s {l2.mean():.3f} m -> {out}")


def record_detected(ckpt: str, out: Path, split: str, batch_size: int) -> None:
    """The ``nodes`` features of every window of the ``split`` episodes of ``ckpt``'s data config
    as the planner sees them (the SDV's ego features + its actor nodes, i.e. the checkpoint's own
    detections), with the expert's future: ``out`` (.npz) to fit a prior on (``fit --features``)."""
    import inmp.model.inmp as inmp_net
    from inmp.jobs.checkpoint import load_module

    module, cfg = load_module(ckpt)
    module.eval()
    if not isinstance(module.net, inmp_net.InmpNet):
        raise SystemExit(f"record --ckpt {ckpt}: an INMP checkpoint is needed (its actor nodes)")
    dm = split_datamodule(cfg, split, batch_size)
    rows: dict[str, list] = {"x": [], "target": [], "episode": []}
    seen: dict = {}
    watch_nodes(module.net, seen)
    with torch.no_grad():
        for batch in dm.val_dataloader():
            module.plan(batch)
            v = batch.ego_future_valid
            ok = torch.ones(batch.batch_size, dtype=torch.bool) if v is None else v.bool()
            rows["x"].append(nodes_features(batch, seen)[ok].numpy())
            rows["target"].append(batch.ego_future[ok][..., :2].numpy())
            ep = np.array([m["episode"] for m in batch.meta])
            rows["episode"].append(ep[ok.numpy()])
    arrays = {k: np.concatenate(v) for k, v in rows.items()}
    np.savez(out, **arrays)
    print(f"{len(arrays['x'])} windows of {len(np.unique(arrays['episode']))} episodes -> {out}")


def fit_on_features(features: Path, out: Path, steps: int, seed: int, val: Path | None) -> None:
    """Fit the ``nodes`` prior on ``record``'s features (every 10th episode picks the step)."""
    d = np.load(features)
    x, y = d["x"].astype(np.float32), d["target"].astype(np.float32)
    net = ceiling.fit(x, y, np.isin(d["episode"], np.unique(d["episode"])[::10]), 1, steps, seed)
    torch.save(net.state_dict(), out)
    if val is not None:
        v = np.load(val)
        l2 = ceiling.evaluate(net, v["x"].astype(np.float32), v["target"].astype(np.float32))[0]
        print(f"nodes prior on {features.name}: {val.name} plan L2 @4 s {l2.mean():.3f} m")
    print(f"-> {out}")


if os.environ.get(ENV_PRIOR):  # also in the spawn workers of the closed loop
    install(
        os.environ[ENV_PRIOR],
        float(os.environ.get(ENV_WEIGHT, "1")),
        float(os.environ.get(ENV_TRUST, "0")),
    )


def main() -> None:
    ap = argparse.ArgumentParser()
    sub = ap.add_subparsers(dest="cmd", required=True)
    f = sub.add_parser("fit")
    f.add_argument("--arm", choices=("ego", "nodes"), default="ego")
    f.add_argument("--episodes", type=int, default=80)
    f.add_argument("--cache", default=".cache/inmp/plan_ceiling")
    f.add_argument("--out", required=True)
    f.add_argument("--steps", type=int, default=3000)
    f.add_argument("--seed", type=int, default=0)
    f.add_argument("--features", help="fit the nodes prior on `record`'s .npz instead")
    f.add_argument("--val-features", help="with --features: also report L2 @4 s on this .npz")
    r = sub.add_parser("record")
    r.add_argument("--ckpt", required=True)
    r.add_argument("--out", required=True)
    r.add_argument("--split", default="train", choices=("train", "val", "test"))
    r.add_argument("--batch-size", type=int, default=8)
    e = sub.add_parser("eval")
    e.add_argument("--prior", required=True)
    e.add_argument("--weight", type=float, default=3.0)
    e.add_argument("--trust", type=float, default=0.0, help="> 0: the trust-region decoding")
    e.add_argument(
        "--safe-eps",
        type=float,
        default=None,
        help="with --trust: also no more expected E_s than the argmin's plus this",
    )
    e.add_argument("overrides", nargs="*", help="inmp.evaluate's Hydra overrides, after --")
    args = ap.parse_args()
    torch.set_num_threads(1)
    if args.cmd == "record":
        torch.set_num_threads(2)
        record_detected(args.ckpt, Path(args.out), args.split, args.batch_size)
        return
    if args.cmd == "fit" and args.features:
        val = Path(args.val_features) if args.val_features else None
        fit_on_features(Path(args.features), Path(args.out), args.steps, args.seed, val)
        return
    if args.cmd == "fit":
        fit_prior(args.arm, args.episodes, Path(args.cache), Path(args.out), args.steps, args.seed)
        return
    if not Path(args.prior).is_file():
        raise SystemExit(f"--prior {args.prior}: no such file; write one with `fit --out`")
    os.environ[ENV_PRIOR], os.environ[ENV_WEIGHT] = args.prior, str(args.weight)
    os.environ[ENV_TRUST] = str(args.trust)
    if args.safe_eps is not None:
        os.environ[ENV_SAFE] = str(args.safe_eps)
    install(args.prior, args.weight, args.trust)
    from inmp.evaluate import main as evaluate

    sys.argv = [sys.argv[0], *args.overrides]
    evaluate()


if __name__ == "__main__":
    main()
