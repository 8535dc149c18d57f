"""TeacherModule (INMP-T, L^T) and StudentModule (INMP-S, L^S) — paper §3.5.

L^T = lambda_O (L_OC + L_OR) + lambda_P L_P.
L^S = L^T on the student + lambda_D (lambda_DO (L_DOC + L_DOR) + lambda_DP L_DP + lambda_DF L_DF),
with the teacher frozen in eval mode. Teacher and student score the same candidates (sampled
once per step from a generator seeded by (seed, step)), so L_DP compares like with like.
Both modules run on one ``InmpDataModule``; validation runs the network at inference (actors
from its own detections) and logs the open-loop metrics of ``inmp.metrics``.
"""

from __future__ import annotations

import zlib
from collections.abc import Callable

import lightning as L
import torch

from inmp.core.sample import Batch
from inmp.jobs.legacy import upgrade
from inmp.jobs.schema import build_net
from inmp.lit.evaluation import AP_MAX_DET, AP_SCORE_THRESH, OpenLoopMetrics
from inmp.lit.optim import make_optimizer
from inmp.losses.config import LossConfig
from inmp.losses.depth import camera_rays, depth_bin_targets, l_depth, ray_depth
from inmp.losses.detection import l_oc, l_oc_focal, l_or
from inmp.losses.distill import l_df, l_doc, l_dor
from inmp.losses.occupancy import agent_raster, l_occ
from inmp.losses.planning import (
    distance_targets,
    distill_planning_loss,
    planning_loss,
    soft_planning_loss,
)
from inmp.model.detection import assign_targets
from inmp.model.inmp import InmpNet, InmpOutput, gather_rows
from inmp.model.node_noise import perturb_actor_nodes
from inmp.model.transfer import init_from_teacher


class InmpModule(L.LightningModule):
    """Shared by teacher and student: the network, L_O + L_P, optimiser, validation metrics."""

    def __init__(self, cfg: dict) -> None:
        super().__init__()
        cfg = upgrade(cfg)  # a checkpoint of the old model layout
        self.save_hyperparameters({"cfg": cfg})
        self.cfg = cfg
        self.net: InmpNet = build_net(cfg["model"], cfg["planner"])
        self.loss_cfg = LossConfig.of(cfg["loss"])
        if self.loss_cfg.lambda_occ and self.net.occupancy is None:
            raise ValueError(
                f"loss.lambda_occ={self.loss_cfg.lambda_occ} trains the occupancy head, but "
                "model.occupancy_hidden is 0 (no head): set it > 0, or loss.lambda_occ=0"
            )
        self.val_metrics = OpenLoopMetrics(future=self.net.sampler.F, dt=self.net.sampler.dt)

    # --- training -----------------------------------------------------------------------
    def _generator(self, batch: Batch, train: bool = False) -> list[torch.Generator]:
        """Candidate sampling RNGs, one per sample, seeded by the run's seed and the sample's
        identity (and the step when training, so each visit draws new candidates): a scene's
        candidates, hence its plan, do not depend on its position in the batch. Teacher and
        student share them (the same candidates, as L_DP needs)."""
        step = self.global_step if train else -1
        return candidate_generators(batch.meta, int(self.cfg["seed"]), step, batch.batch_size)

    def supervised(self, out: InmpOutput, batch: Batch) -> tuple[dict[str, torch.Tensor], object]:
        """L_OC, L_OR (§3.2) and L_P (eq. 14) of one forward pass; also the anchor targets."""
        tg = assign_targets(
            self.net.anchors,
            self.net.sdv_relative(batch.agent_boxes, batch.ego_speed, batch.agent_valid),
            batch.agent_cls,
            batch.agent_valid,
            self.net.anchor_cfg,
        )
        terms = {
            "L_OC": self._l_oc(out.cls_logits, tg.labels),
            "L_OR": l_or(out.reg, tg.reg_targets, tg.labels),
            "L_P": self.l_p(out),
        }
        if self.loss_cfg.lambda_depth and out.depth_logits is not None:
            terms["L_DEPTH"] = l_depth(out.depth_logits, self.depth_targets(batch))
        if self.loss_cfg.lambda_occ and out.occupancy is not None:
            occ, vel = agent_raster(
                batch.agent_boxes, batch.agent_cls, batch.agent_valid, self.net.bev_cfg.grid
            )
            terms["L_OCC"] = l_occ(*out.occupancy, occ, vel, self.net.anchor_cfg.vel_scale)
        return terms, tg

    def _l_oc(self, cls_logits: torch.Tensor, labels: torch.Tensor) -> torch.Tensor:
        """L_OC as ``loss.cls_loss`` says: focal (every anchor) | hard_negative (SSD mining)."""
        lc = self.loss_cfg
        if lc.cls_loss == "focal":
            return l_oc_focal(cls_logits, labels, lc.focal_gamma, lc.focal_alpha)
        return l_oc(cls_logits, labels, lc.neg_pos_ratio)

    def depth_targets(self, batch: Batch) -> torch.Tensor:
        """The t0 frame's depth bin per camera feature cell [B, C, h, w] (-1: no hit in D),
        from the GT agents and the ground plane (``inmp.losses.depth``)."""
        frustum = self.net.encoder.lift_splat.frustum  # [D, h, w, 3] (u, v, d)
        origin, direction = camera_rays(
            frustum[0, ..., :2], batch.intrinsics.double(), batch.cam_to_ego.double()
        )
        depth = ray_depth(
            origin, direction, batch.agent_boxes.double(), batch.agent_cls, batch.agent_valid
        )
        return depth_bin_targets(depth, frustum[:, 0, 0, 2]).to(batch.images.device)

    def l_p(self, out: InmpOutput) -> torch.Tensor:
        """L_P (eq. 14) with the GT candidate as the target (``loss.p_target: hard``, the
        paper's) or distance-aware soft targets over all candidates (``soft``)."""
        nodes = out.nodes
        if self.loss_cfg.p_target == "soft":
            tau = self.loss_cfg.p_temperature
            q, q_pair = distance_targets(out.cand, nodes.gt, nodes.gt_valid, tau)
            return soft_planning_loss(
                out.plan.marginals,
                out.plan.pair_marginals,
                q,
                q_pair,
                nodes.valid & nodes.gt_valid,
                ego_weight=self.loss_cfg.p_ego_weight,
            )
        if out.U_mask is None:
            raise ValueError("loss.p_target=hard needs the GT inserted among the candidates")
        target = torch.where(
            nodes.gt_valid, torch.zeros_like(nodes.cls), torch.full_like(nodes.cls, -1)
        )
        return planning_loss(
            out.plan.marginals,
            out.plan.pair_marginals,
            nodes.valid,
            target.long(),
            out.U_mask,
            ego_weight=self.loss_cfg.p_ego_weight,
        )

    def total(self, terms: dict[str, torch.Tensor]) -> torch.Tensor:
        lc = self.loss_cfg
        loss = lc.lambda_o * (terms["L_OC"] + terms["L_OR"]) + lc.lambda_p * terms["L_P"]
        if "L_DEPTH" in terms:
            loss = loss + lc.lambda_depth * terms["L_DEPTH"]
        if "L_OCC" in terms:
            loss = loss + lc.lambda_occ * terms["L_OCC"]
        return loss

    def forward_train(self, batch: Batch, batch_idx: int) -> tuple[InmpOutput, dict]:
        gens = self._generator(batch, train=self.training)
        nodes = self.net.gt_nodes(batch)
        if self.training:  # validation's losses stay on the GT state (comparable across runs)
            lc = self.loss_cfg
            nodes = perturb_actor_nodes(nodes, lc.node_noise, lc.node_noise_prob, gens)
        # Soft targets need no GT among the candidates: training then sees the candidate set
        # that inference sees (the GT is never sampled).
        hard = self.loss_cfg.p_target == "hard"
        cand, U = self.net.candidates(nodes, gens, with_gt=hard, route=batch.route)
        out = self.net(
            batch,
            nodes=nodes,
            cand=cand,
            U_mask=U,
            run_detection=False,
            need_choice=self.needs_choice,
        )
        return out, {}

    @property
    def needs_choice(self) -> bool:
        """Whether the training loss uses tau* (only L_DP does)."""
        return False

    def loss_terms(self, batch: Batch, batch_idx: int) -> dict[str, torch.Tensor]:
        """Every loss term of one teacher-forced forward (supervised + distillation)."""
        out, extra = self.forward_train(batch, batch_idx)
        terms, tg = self.supervised(out, batch)
        terms.update(self.distillation(out, tg, batch, extra))
        return terms

    def training_step(self, batch: Batch, batch_idx: int) -> torch.Tensor:
        terms = self.loss_terms(batch, batch_idx)
        loss = self.total(terms)
        check_finite(loss, terms, self.global_step)
        B = batch.batch_size
        self.log_dict(
            {f"train/{k}": v.detach() for k, v in terms.items()}, batch_size=B, sync_dist=True
        )
        self.log("train/loss", loss.detach(), prog_bar=True, batch_size=B, sync_dist=True)
        return loss

    def distillation(self, out: InmpOutput, tg, batch: Batch, extra: dict) -> dict:
        return {}

    # --- validation ---------------------------------------------------------------------
    def validation_step(self, batch: Batch, batch_idx: int) -> None:
        terms = self.loss_terms(batch, batch_idx)
        B = batch.batch_size
        self.log_dict({f"val/{k}": v for k, v in terms.items()}, batch_size=B, sync_dist=True)
        self.log("val/loss", self.total(terms), batch_size=B, sync_dist=True)
        out = self.net(batch, generator=self._generator(batch))
        # The same candidates' planner with privileged perception (GT actors, no GT inserted)
        # separates prediction / planning errors from detection errors.
        out_gt = self.net(
            batch,
            nodes=self.net.gt_actor_nodes(batch),
            run_detection=False,
            F_b=out.F_b,
            generator=self._generator(batch),
        )
        ap_dets = self.net.detect(
            out.cls_logits,
            out.reg,
            batch.ego_speed,
            score_thresh=AP_SCORE_THRESH,
            max_det=AP_MAX_DET,
        )
        self.val_metrics.update(out, batch, out_gt=out_gt, ap_detections=ap_dets)

    def on_validation_epoch_end(self) -> None:
        values = self.val_metrics.compute()
        self.log_dict({f"val/{k}": v for k, v in values.items()}, sync_dist=False)
        self.val_metrics.reset()

    # --- inference (closed loop, evaluation) -------------------------------------------
    @torch.no_grad()
    def plan(
        self, batch: Batch, perception: str = "learned", tracker: Callable | None = None
    ) -> dict[str, torch.Tensor]:
        """One planning step at inference: ``ego_plan`` [B, F, 3] (tau_0*, t0 ego frame) plus
        ``boxes`` / ``scores`` / ``cls`` / ``valid`` of the detections and ``predictions``
        [B, N, F, 3] of the actors planned against (``actor_boxes`` [B, N, 7], ``actor_cls``,
        ``actor_valid`` [B, N]). The candidates
        come from a generator seeded with the run's seed: the same input gives the same plan.

        perception: ``learned`` plans against the network's own detections; ``gt`` against
        the batch's GT agents (exact present state; their futures must not be in the batch)
        and skips detection: the boxes returned are then the GT agents'; ``tracked`` hands the
        detections (score >= ``tracker.birth_score``) to ``tracker(detections) -> detections``
        (``inmp.closed_loop.tracking``) and plans against what it returns."""
        gen = self._generator(batch)
        if perception == "learned":
            out = self.net(batch, generator=gen)
            d = out.detections
            boxes, scores, cls, valid = d.boxes, d.scores, d.cls, d.valid
        elif perception == "gt":
            out = self.net(
                batch, nodes=self.net.gt_actor_nodes(batch), run_detection=False, generator=gen
            )
            boxes, cls, valid = batch.agent_boxes, batch.agent_cls, batch.agent_valid
            scores = valid.to(boxes.dtype)
        elif perception == "tracked":
            if tracker is None:
                raise ValueError("perception=tracked needs a tracker (NetworkPolicy makes one)")
            F_b = self.net.encode(batch)
            d = tracker(
                self.net.detect(
                    *self.net.heads(F_b, batch.ego_speed),
                    batch.ego_speed,
                    score_thresh=tracker.birth_score,
                )
            )
            nodes = self.net.detection_nodes(batch, d)
            out = self.net(batch, nodes=nodes, run_detection=False, generator=gen, F_b=F_b)
            boxes, scores, cls, valid = d.boxes, d.scores, d.cls, d.valid
        else:
            raise ValueError(f"perception={perception!r} must be learned, gt or tracked")
        take = out.nodes.source.clamp_min(0)
        actor_boxes = gather_rows(boxes, take)
        return {
            "ego_plan": out.ego_plan,
            "boxes": boxes,
            "scores": scores,
            "cls": cls,
            "valid": valid,
            "predictions": out.actor_predictions,
            "actor_boxes": actor_boxes,
            "actor_cls": gather_rows(cls, take),
            "actor_valid": out.nodes.valid[:, 1:],
        }

    # --- optimisation -------------------------------------------------------------------
    def trainable_parameters(self):
        return [p for p in self.net.parameters() if p.requires_grad]

    def configure_optimizers(self):
        return make_optimizer(self.cfg, self.trainable_parameters())


class TeacherModule(InmpModule):
    """INMP-T: the network with the optical-flow branch, trained with L^T."""

    def __init__(self, cfg: dict) -> None:
        if not upgrade(cfg)["model"]["bev"]["use_flow"]:
            raise ValueError(
                "TeacherModule needs model.bev.use_flow=true (experiment=inmp_t sets it)"
            )
        super().__init__(cfg)


class StudentModule(InmpModule):
    """INMP-S (and INMP-S-ND, NINMP-S): no flow; distilled from a frozen teacher when any of
    loss.do / loss.dp / loss.df is on."""

    def __init__(self, cfg: dict) -> None:
        super().__init__(cfg)
        lc = self.loss_cfg
        self.distill_on = {"do": lc.do, "dp": lc.dp, "df": lc.df}
        # The teacher is kept out of the module's state dict and optimiser on purpose.
        self._teacher: list[InmpNet] = []
        if any(self.distill_on.values()):
            self._teacher.append(load_teacher_net(cfg["teacher"]["ckpt"]))
            if cfg["teacher"].get("init_student", False):
                init_from_teacher(self.net, self._teacher[0])

    @property
    def needs_choice(self) -> bool:
        return self.distill_on["dp"] and bool(self._teacher)

    @property
    def teacher(self) -> InmpNet | None:
        if not self._teacher:
            return None
        t = self._teacher[0]
        if next(t.parameters()).device != self.device:
            t.to(self.device)
        return t.eval()

    def forward_train(self, batch: Batch, batch_idx: int) -> tuple[InmpOutput, dict]:
        out, extra = super().forward_train(batch, batch_idx)
        if self.teacher is not None:  # the same actors and candidates as the student
            with torch.no_grad():
                extra["teacher"] = self.teacher(
                    batch,
                    nodes=out.nodes,
                    cand=out.cand,
                    U_mask=out.U_mask,
                    run_detection=False,
                    need_choice=self.needs_choice,
                )
        return out, extra

    def distillation(self, out: InmpOutput, tg, batch: Batch, extra: dict) -> dict:
        t: InmpOutput | None = extra.get("teacher")
        if t is None:
            return {}
        lc, terms = self.loss_cfg, {}
        if self.distill_on["do"]:
            terms["L_DOC"] = l_doc(out.cls_logits, t.cls_logits, lc.distill_temperature)
            terms["L_DOR"] = l_dor(out.reg, t.reg, tg.reg_targets, tg.labels)
        if self.distill_on["dp"]:
            n = out.nodes
            terms["L_DP"] = distill_planning_loss(
                out.plan.marginals,
                out.plan.pair_marginals,
                t.plan.marginals,
                t.plan.pair_marginals,
                out.plan.chosen,
                t.plan.chosen,
                out.cand,
                n.gt,
                n.gt_valid,
                n.valid,
            )
        if self.distill_on["df"]:
            terms["L_DF"] = l_df(out.F_b, t.F_b)
        return terms

    def total(self, terms: dict[str, torch.Tensor]) -> torch.Tensor:
        lc = self.loss_cfg
        loss = super().total(terms)
        zero = loss.new_zeros(())
        d = (
            lc.lambda_do * (terms.get("L_DOC", zero) + terms.get("L_DOR", zero))
            + lc.lambda_dp * terms.get("L_DP", zero)
            + lc.lambda_df * terms.get("L_DF", zero)
        )
        return loss + lc.lambda_d * d


def candidate_generators(
    meta: list[dict] | dict, seed: int, step: int, batch_size: int
) -> list[torch.Generator]:
    """One CPU generator per sample, seeded from (seed, step, the sample's source / episode / t0)
    with a stable hash (crc32; Python's ``hash`` of a str changes between processes)."""
    metas = [meta] if isinstance(meta, dict) else list(meta)
    if len(metas) != batch_size:  # a batch built by hand, without identities: one per position
        metas = [{"position": b} for b in range(batch_size)]
    gens = []
    for m in metas:
        key = "/".join(str(m.get(k, "")) for k in ("source", "episode", "t0", "position"))
        g = torch.Generator(device="cpu")
        g.manual_seed((zlib.crc32(key.encode()) * 1_000_003 + seed * 7919 + step) % (2**63 - 1))
        gens.append(g)
    return gens


def load_teacher_net(path: str) -> InmpNet:
    """The frozen teacher network from a TeacherModule checkpoint (eval mode, no grad)."""
    module = TeacherModule.load_from_checkpoint(path, map_location="cpu")
    net = module.net.eval()
    # distillation needs the marginals the teacher was trained to produce, not the ones of the
    # eval-only keys (EVAL_ONLY_KEYS: w_g's route prior, E_r, E_s's eval margins), which would
    # make a student depend on keys that are meant to change no weight
    net.use_training_energies()
    for p in net.parameters():
        p.requires_grad_(False)
    return net


def check_finite(loss: torch.Tensor, terms: dict[str, torch.Tensor], step: int) -> None:
    """Raise one clear error naming every loss term when the total loss is not finite."""
    if not torch.isfinite(loss):
        bad = {k: float(v) for k, v in terms.items()}
        # what is on disk is said by inmp.lit.guards.FiniteGuard, which writes crash.ckpt
        raise FloatingPointError(f"non-finite training loss at step {step}: {bad}")
