"""INMP-S initialised from INMP-T (beyond the paper, whose §3.5 distils through losses only).

Teacher and student are one network but for the flow branch: every tensor of the student has a
namesake of the same shape in the teacher, except the temporal fusion's first 1x1 conv, whose
input holds each frame's lifted [f, f'] in the teacher and f alone in the student. That conv
takes the teacher's columns of f and of F_m (``TemporalFusion.input_index``), i.e. the teacher's
response with f' = 0. A student started there has the teacher's training steps behind it at no
cost in wall time; the distillation losses then pull it towards the teacher's outputs as before.
A student with E_x, E_h or E_m (``inmp.model.interaction``, ``inmp.model.ego_history``,
``inmp.model.route_ahead``) from a teacher without them keeps their own initialisation (zero
energy), so a cached teacher serves a student that adds the terms.
"""

from __future__ import annotations

import torch
from torch import nn

from inmp.model.temporal import TemporalFusion

# the student's own energies, zero at init: model config key -> InmpNet attribute
STUDENT_TERMS = {"interaction": "E_x", "ego_history": "E_h", "route_ahead": "E_m"}


@torch.no_grad()
def init_from_teacher(student: nn.Module, teacher: nn.Module) -> int:
    """Copy ``teacher``'s weights and buffers into ``student`` (both ``InmpNet``) in place.

    Returns how many tensors were copied (E_x's / E_h's / E_m's not where the teacher has none).
    Raises ValueError naming the first tensor the teacher lacks or cannot supply (another
    architecture than the student's plus flow)."""
    wider = {name: mod for name, mod in teacher.named_modules() if isinstance(mod, TemporalFusion)}
    sliced: dict[str, torch.Tensor] = {}
    for name, mod in student.named_modules():
        if isinstance(mod, TemporalFusion):
            if name not in wider:
                raise ValueError(f"init from the teacher: it has no temporal fusion {name!r}")
            key = f"{name}.net.0.weight" if name else "net.0.weight"
            sliced[key] = wider[name].net[0].weight[:, mod.input_index(wider[name])]
    theirs = teacher.state_dict()
    own = student.state_dict()
    # student terms the teacher was trained without: they keep their zero init
    skip = set(STUDENT_TERMS.values()) - {k.split(".", 1)[0] for k in theirs}
    copied = 0
    for key, v in own.items():
        t = sliced.get(key, theirs.get(key))
        if t is None and key.split(".", 1)[0] in skip:
            continue
        if t is None or t.shape != v.shape:
            got = "nothing" if t is None else f"shape {tuple(t.shape)}"
            raise ValueError(
                f"init from the teacher: the student's {key} {tuple(v.shape)} gets {got} from "
                "the teacher; teacher and student must share the model config but for "
                "model.bev.use_flow (or set teacher.init_student=false)"
            )
        v.copy_(t)
        copied += 1
    return copied
