"""BaselineModule: CIL, VTP and the ego-status MLP (paper §4.3) on the same ``InmpDataModule``.

``python -m inmp.train experiment=cil | vtp | ego_mlp``. The network is picked by
``cfg["baseline"]["name"]`` (the experiment's ``baseline`` block, which holds the network's
hyper-parameters too), not by ``experiment_name``, so a renamed or derived experiment keeps its
network. From the ``model`` group only ``image_size``, ``num_past`` and ``sampler.future`` /
``sampler.dt`` are read (so horizons match the main model's); the rest is the InmpNet preset.

Training: L_plan = L1, smooth L1 or the mean waypoint displacement ``l2`` (``baseline.loss``)
between the waypoints and ``Batch.ego_future[..., :2]``, logged as ``train/L_plan`` and
``train/loss``; optimiser and schedule are the main model's (``cfg["optim"]``). Validation
logs ``val/L_plan``, ``val/loss`` and the main model's open-loop planning metrics
(``PlanningL2``: ``val/plan_L2@4.0s``, ...; ``PlanCollisionRate`` against the GT agents'
futures), so the tables line up.

Inference, the same API as ``InmpModule.plan``: ``plan(batch) -> {"ego_plan": [B, F, 3]}``,
(x, y, yaw) in the t0 ego frame, yaw the heading between consecutive waypoints. Baselines have
no detections or predictions, so those keys are absent.
"""

from __future__ import annotations

import dataclasses

import lightning as L
import torch
import torch.nn.functional as F

from inmp.core.sample import Batch
from inmp.data.windows import WindowConfig
from inmp.jobs.legacy import upgrade
from inmp.lit.modules import check_finite
from inmp.lit.optim import make_optimizer
from inmp.metrics import PlanCollisionRate, PlanningL2, headings_from_xy
from inmp.model.baselines import BaselineConfig, build_baseline, extrapolate_padded_past


def displacement_loss(xy: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """The mean waypoint displacement (m) of [B, F, 2] waypoints: the metric's own L2."""
    return ((xy - target).square().sum(-1) + 1e-12).sqrt().mean()


LOSSES = {"l1": F.l1_loss, "smooth_l1": F.smooth_l1_loss, "l2": displacement_loss}


def baseline_config(cfg: dict) -> BaselineConfig:
    """BaselineConfig from the composed job config (``baseline`` block + model horizons)."""
    b = dict(cfg.get("baseline") or {})
    if "name" not in b:
        raise ValueError(
            "stage=baseline needs baseline.name (cil | vtp | ego_mlp); use "
            "experiment=cil, experiment=vtp or experiment=ego_mlp"
        )
    b.pop("loss", None)
    m, w = cfg["model"], (cfg.get("data") or {}).get("window") or {}
    d = WindowConfig()  # what the data serves for keys the window leaves out
    return BaselineConfig(
        **b,
        route_shape=(
            int(w.get("route_branches", d.route_branches)),
            int(w.get("route_points", d.route_points)),
        ),
        image_size=tuple(m["bev"]["image_size"]),
        num_past=int(m["bev"]["num_past"]),
        future=int(m["sampler"]["future"]),
    )


class BaselineModule(L.LightningModule):
    """One of the baseline planners trained by imitation of the expert's future waypoints."""

    def __init__(self, cfg: dict) -> None:
        super().__init__()
        cfg = upgrade(cfg)  # a checkpoint of the old model layout
        self.save_hyperparameters({"cfg": cfg})
        self.cfg = cfg
        self.bcfg = baseline_config(cfg)
        loss = (cfg.get("baseline") or {}).get("loss", "smooth_l1")
        if loss not in LOSSES:
            raise ValueError(f"baseline.loss={loss!r} is unknown; use one of {sorted(LOSSES)}")
        self.loss_fn = LOSSES[loss]
        self.net = build_baseline(self.bcfg)
        self.dt = dt = float(cfg["model"]["sampler"]["dt"])
        F_ = self.bcfg.future
        self.plan_l2 = PlanningL2(num_steps=F_, dt=dt)
        self.plan_col = PlanCollisionRate(num_steps=F_, dt=dt)

    def forward(self, batch: Batch) -> torch.Tensor:
        """Waypoints [B, F, 2] (x, y) in the t0 ego frame."""
        return self.net(batch.images, batch.ego_past, batch.ego_speed, batch.command, batch.route)

    def plan_loss(self, xy: torch.Tensor, batch: Batch) -> torch.Tensor:
        expert = batch.ego_future[..., :2]
        if expert.shape != xy.shape:
            raise ValueError(
                f"ego_future has {expert.shape[1]} steps, the baseline predicts "
                f"{xy.shape[1]}; set model.sampler.future to data.window.future"
            )
        if batch.ego_future_valid is not None:  # a data driver's future is not a target
            keep = batch.ego_future_valid
            if not bool(keep.any()):
                return xy.sum() * 0.0
            xy, expert = xy[keep], expert[keep]
        return self.loss_fn(xy, expert)

    def training_step(self, batch: Batch, batch_idx: int) -> torch.Tensor:
        loss = self.plan_loss(self(batch), batch)
        check_finite(loss, {"L_plan": loss}, self.global_step)
        B = batch.batch_size
        self.log("train/L_plan", loss.detach(), batch_size=B, sync_dist=True)
        self.log("train/loss", loss.detach(), prog_bar=True, batch_size=B, sync_dist=True)
        return loss

    def validation_step(self, batch: Batch, batch_idx: int) -> None:
        xy = self(batch)
        loss = self.plan_loss(xy, batch)
        B = batch.batch_size
        self.log("val/L_plan", loss, batch_size=B, sync_dist=True)
        self.log("val/loss", loss, batch_size=B, sync_dist=True)
        plan = with_headings(xy)
        self.plan_l2.update(plan, batch.ego_future)
        self.plan_col.update(
            plan,
            batch.ego_size,
            batch.agent_future,
            batch.agent_future_valid,
            batch.agent_boxes[..., 2:4],
        )

    def on_validation_epoch_end(self) -> None:
        values = {**self.plan_l2.compute(), **self.plan_col.compute()}
        self.log_dict({f"val/{k}": v.float() for k, v in values.items()}, sync_dist=False)
        self.plan_l2.reset()
        self.plan_col.reset()

    @torch.no_grad()
    def plan(self, batch: Batch, perception: str = "learned") -> dict[str, torch.Tensor]:
        """One planning step at inference: ``ego_plan`` [B, F, 3] (x, y, yaw), t0 ego frame.

        perception (learned | gt) is accepted for ``InmpModule.plan``'s API and otherwise
        ignored: a baseline plans from cameras and ego state, never from actors."""
        if perception not in ("learned", "gt", "tracked"):
            raise ValueError(f"perception={perception!r} must be learned, gt or tracked")
        padded = padded_frames(batch.meta, batch.batch_size)
        if bool(padded.any()):
            past = extrapolate_padded_past(batch.ego_past, batch.ego_speed, padded, self.dt)
            batch = dataclasses.replace(batch, ego_past=past)
        return {"ego_plan": with_headings(self(batch))}

    # Adam + warm-up / cosine from cfg["optim"], exactly as the main model trains.
    def configure_optimizers(self):
        return make_optimizer(self.cfg, [p for p in self.net.parameters() if p.requires_grad])


def padded_frames(meta: list[dict] | None, B: int) -> torch.Tensor:
    """[B] int64: how many of each sample's first past frames repeat the next one, from the
    closed loop's ``meta["frame_steps"]`` (the padded start repeats step 0); 0 without it."""
    out = torch.zeros(B, dtype=torch.long)
    for b, m in enumerate(meta or []):
        steps = list((m or {}).get("frame_steps") or [])
        if steps:
            out[b] = sum(s == steps[0] for s in steps) - 1
    return out


def with_headings(xy: torch.Tensor) -> torch.Tensor:
    """[B, F, 2] waypoints -> [B, F, 3] (x, y, yaw), yaw from consecutive waypoints."""
    return torch.cat([xy, headings_from_xy(xy)[..., None]], -1)
