"""GPU smoke test (skipped without a GPU): one teacher-forced training step of the tiny INMP
student on CUDA, as the trainer runs it: finite loss and gradients, every output on the GPU."""

from __future__ import annotations

import torch
from omegaconf import OmegaConf

from inmp.core.grid import BevGrid
from inmp.lit.modules import StudentModule
from tests.helpers.compose import compose
from tests.helpers.fakes import random_batch
from tests.helpers.run_if import RunIf


@RunIf(min_gpus=1)
def test_tiny_forward_backward_on_cuda(tmp_path):
    cfg = compose(["experiment=inmp_s_nd", "data=synthetic_tiny", "model=tiny"], tmp_path)
    cfg = OmegaConf.to_container(cfg, resolve=True)
    torch.manual_seed(0)
    module = StudentModule(cfg).cuda().train()
    grid = BevGrid(**cfg["data"]["grid"])
    batch = random_batch(2, cfg["data"]["image_size"], grid.shape).validate().to("cuda")
    out, _ = module.forward_train(batch, 0)
    terms, _ = module.supervised(out, batch)
    loss = module.total(terms)
    for name, t in {
        "F_b": out.F_b,
        "cls_logits": out.cls_logits,
        "reg": out.reg,
        "marginals": out.plan.marginals,
        "loss": loss,
    }.items():
        assert t.is_cuda, f"{name} is on {t.device}"
    assert torch.isfinite(loss), {k: float(v) for k, v in terms.items()}
    loss.backward()
    grads = [p.grad for p in module.parameters() if p.grad is not None]
    assert grads, "no parameter received a gradient"
    assert all(g.is_cuda and bool(torch.isfinite(g).all()) for g in grads)
