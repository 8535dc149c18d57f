"""INMP-S initialised from INMP-T (inmp.model.transfer): it starts as the teacher with f' = 0."""

from __future__ import annotations

from types import SimpleNamespace

import pytest
import torch

from inmp.jobs.config import group_config
from inmp.jobs.schema import build_net
from inmp.model.transfer import init_from_teacher
from tests.helpers.fakes import random_batch
from tests.test_inmp_net import PLANNER, _grid


def _pair(**bev) -> tuple[torch.nn.Module, torch.nn.Module, dict]:
    s_cfg = group_config("model", "tiny", {"bev": bev})
    t_cfg = group_config("model", "tiny", {"bev": {**bev, "use_flow": True}})
    torch.manual_seed(0)
    teacher = build_net(t_cfg, PLANNER)
    torch.manual_seed(1)
    student = build_net(s_cfg, PLANNER)
    batch = random_batch(2, s_cfg["bev"]["image_size"], _grid(s_cfg).shape, flow=True)
    for m in teacher.modules():  # the BatchNorm statistics of data, not the init's 0 / 1
        if isinstance(m, torch.nn.BatchNorm2d):
            m.momentum = 1.0
    with torch.no_grad():
        teacher.train()(batch.validate(), generator=torch.Generator().manual_seed(0))
    return teacher.eval(), student.eval(), s_cfg


@pytest.mark.parametrize("frames", ["world", "both"])
def test_the_student_starts_as_the_teacher_with_its_flow_features_zeroed(frames):
    teacher, student, cfg = _pair(temporal_frames=frames)
    assert init_from_teacher(student, teacher) == len(student.state_dict())
    theirs = teacher.state_dict()
    for key, v in student.state_dict().items():
        if v.shape == theirs[key].shape:
            assert torch.equal(v, theirs[key]), key
    # the teacher with f' = 0: its fusion sees zeros in the flow columns the student lacks
    teacher.encoder.flow_encoder.register_forward_hook(lambda m, i, out: torch.zeros_like(out))
    batch = random_batch(2, cfg["bev"]["image_size"], _grid(cfg).shape, flow=True).validate()
    with torch.no_grad():
        s = student(batch, generator=torch.Generator().manual_seed(0))
        t = teacher(batch, generator=torch.Generator().manual_seed(0))
    assert torch.allclose(s.F_b, t.F_b, atol=1e-5)
    assert torch.allclose(s.cls_logits, t.cls_logits, atol=1e-4)
    assert s.F_b.std((2, 3)).mean() > 0.1  # F_b varies over the grid: the lift reaches it


def test_the_fusion_columns_against_a_loop():
    teacher, student, _ = _pair(temporal_frames="both")
    fs, ft = student.encoder.temporal, teacher.encoder.temporal
    idx = fs.input_index(ft).tolist()
    want = []
    for stack in range(2):
        for t in range(fs.num_past):
            for c in range(
                fs.lifted_ch
            ):  # the student's f is the first Cl of the teacher's [f, f']
                want.append(stack * fs.num_past * ft.lifted_ch + t * ft.lifted_ch + c)
    want += [2 * fs.num_past * ft.lifted_ch + m for m in range(fs.map_ch)]
    assert idx == want and ft.lifted_ch == 2 * fs.lifted_ch
    assert len(idx) == fs.net[0].weight.shape[1]


def test_another_architecture_is_refused_by_name():
    teacher, _, _ = _pair()
    other = build_net(group_config("model", "tiny", {"bev": {"bev_channels": 24}}), PLANNER)
    with pytest.raises(ValueError, match=r"teacher.init_student=false"):
        init_from_teacher(other, teacher)


@pytest.mark.parametrize("init", [True, False])
def test_the_student_module_follows_teacher_init_student(monkeypatch, tmp_path, init):
    from hydra import compose, initialize_config_dir
    from omegaconf import OmegaConf, open_dict

    from inmp.jobs.config import conf_dir
    from inmp.lit import modules

    teacher, _, _ = _pair()
    monkeypatch.setattr(
        modules.TeacherModule,
        "load_from_checkpoint",
        classmethod(lambda cls, path, map_location=None: SimpleNamespace(net=teacher)),
    )
    with initialize_config_dir(config_dir=str(conf_dir()), version_base="1.3"):
        cfg = compose(
            config_name="train",
            overrides=[
                "data=synthetic_tiny",
                "model=tiny",
                "teacher.ckpt=t.ckpt",
                f"teacher.init_student={str(init).lower()}",
            ],
        )
    with open_dict(cfg):
        cfg.paths = {"root_dir": str(tmp_path), "output_dir": str(tmp_path), "cache_dir": "c"}
    module = modules.StudentModule(OmegaConf.to_container(cfg, resolve=True))
    key = "head.cls.0.weight"
    same = torch.equal(module.net.state_dict()[key], teacher.state_dict()[key])
    assert same == init
