"""The sample / batch contract shared by every data source.

All geometry is ego-centred at t0 (the newest past frame): metres, x forward, y left, z up,
yaw counter-clockwise; the ego frame's origin is the ego's centre on the ground. Time axes are
chronological: past index 0 is t0 - (T-1) * 0.5 s, index T-1 is t0; future index f is
t0 + (f+1) * 0.5 s. Cameras use the OpenCV convention (x right, y down, z forward).

Symbols (paper §3.1): ``images`` are I_t^k, ``flow`` is the backward flow O_t^k (eq. 2),
``hd_map`` is M_t0.

A ``Sample`` has no batch axis; ``Batch`` has the same fields with a leading B. Agents are padded
to a fixed ``N`` (``max_agents``) so batches have one shape under DDP; padding rows have
``agent_valid`` False and class 0.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields

import numpy as np
import torch

NUM_CAMERAS = 6
CAMERA_NAMES = (
    "CAM_FRONT",
    "CAM_FRONT_LEFT",
    "CAM_FRONT_RIGHT",
    "CAM_BACK",
    "CAM_BACK_LEFT",
    "CAM_BACK_RIGHT",
)
COMMANDS = ("follow", "left", "right")


class ContractError(ValueError):
    """A sample or batch that breaks the contract; the message names the field and the fix."""


@dataclass
class Sample:
    """One training / evaluation window. T past frames, C cameras, N agents, F future steps.

    images: [T, C, 3, H, W] uint8 RGB.
    intrinsics: [C, 3, 3] float32, for the stored H x W.
    cam_to_ego: [C, 4, 4] float32, camera -> ego frame (fixed rig).
    ego_past_poses: [T, 4, 4] float32, ego frame at past time t -> ego frame at t0
        (index T-1 is the identity).
    hd_map: [M, Hb, Wb] float32 in [0, 1]; rows along x, columns along y (``inmp.core.grid``).
    agent_boxes: [N, 7] float32 (x, y, w, l, yaw, vx, vy) at t0; w across, l along the heading.
    agent_cls: [N] int64, inmp.VEHICLE / inmp.PEDESTRIAN, 0 for padding.
    agent_valid: [N] bool.
    agent_past: [N, T, 3] float32 (x, y, yaw); agent_past_valid [N, T] bool.
    agent_future: [N, F, 3] float32 (x, y, yaw); agent_future_valid [N, F] bool.
    ego_past: [T, 3] float32 (x, y, yaw); ego_future: [F, 3] float32.
    ego_speed: [] float32 m/s at t0.
    ego_size: [2] float32 (w, l).
    route: [R, P, 2] float32: the route ahead of the ego as R polylines, the lanes it allows
        (E_g takes the nearest; a route of one lane repeats it).
    command: [] int64 index into COMMANDS.
    flow: [T, C, 2, H, W] float32 backward flow in pixels (teacher only), else None; index 0
        (no previous frame) is zero.
    ego_future_valid: [] bool, whether ``ego_future`` is an expert's (the SDV's L_P target);
        None means True. False for episodes of a data driver (``data.synthetic.extra_train``),
        which train every other term.
    meta: free-form identifiers (source, episode, t0 step); not collated into tensors.
    """

    images: torch.Tensor
    intrinsics: torch.Tensor
    cam_to_ego: torch.Tensor
    ego_past_poses: torch.Tensor
    hd_map: torch.Tensor
    agent_boxes: torch.Tensor
    agent_cls: torch.Tensor
    agent_valid: torch.Tensor
    agent_past: torch.Tensor
    agent_past_valid: torch.Tensor
    agent_future: torch.Tensor
    agent_future_valid: torch.Tensor
    ego_past: torch.Tensor
    ego_future: torch.Tensor
    ego_speed: torch.Tensor
    ego_size: torch.Tensor
    route: torch.Tensor
    command: torch.Tensor
    flow: torch.Tensor | None = None
    ego_future_valid: torch.Tensor | None = None
    meta: dict = field(default_factory=dict)

    def validate(self, num_cameras: int = NUM_CAMERAS) -> "Sample":
        """Check shapes, dtypes and finiteness; raise ContractError naming the field."""
        _validate(self, batched=False, num_cameras=num_cameras)
        return self


@dataclass
class Batch(Sample):
    """A collated batch: every tensor field of ``Sample`` with a leading B; ``meta`` a list."""

    def validate(self, num_cameras: int = NUM_CAMERAS) -> "Batch":
        _validate(self, batched=True, num_cameras=num_cameras)
        return self

    def to(self, device: torch.device | str) -> "Batch":
        kw = {f.name: getattr(self, f.name) for f in fields(self)}
        for k, v in kw.items():
            if isinstance(v, torch.Tensor):
                kw[k] = v.to(device, non_blocking=True)
        return Batch(**kw)

    def pin_memory(self) -> "Batch":
        """Called by DataLoader(pin_memory=True) for custom batch types."""
        kw = {f.name: getattr(self, f.name) for f in fields(self)}
        for k, v in kw.items():
            if isinstance(v, torch.Tensor):
                kw[k] = v.pin_memory()
        return Batch(**kw)

    @property
    def batch_size(self) -> int:
        return int(self.images.shape[0])


# name -> (dims, dtype); dims use letters bound on first sight, ints are exact sizes.
_SPEC: dict[str, tuple[tuple, torch.dtype]] = {
    "images": (("T", "C", 3, "H", "W"), torch.uint8),
    "intrinsics": (("C", 3, 3), torch.float32),
    "cam_to_ego": (("C", 4, 4), torch.float32),
    "ego_past_poses": (("T", 4, 4), torch.float32),
    "hd_map": (("M", "Hb", "Wb"), torch.float32),
    "agent_boxes": (("N", 7), torch.float32),
    "agent_cls": (("N",), torch.int64),
    "agent_valid": (("N",), torch.bool),
    "agent_past": (("N", "T", 3), torch.float32),
    "agent_past_valid": (("N", "T"), torch.bool),
    "agent_future": (("N", "F", 3), torch.float32),
    "agent_future_valid": (("N", "F"), torch.bool),
    "ego_past": (("T", 3), torch.float32),
    "ego_future": (("F", 3), torch.float32),
    "ego_speed": ((), torch.float32),
    "ego_size": ((2,), torch.float32),
    "route": (("R", "P", 2), torch.float32),
    "command": ((), torch.int64),
    "flow": (("T", "C", 2, "H", "W"), torch.float32),
    "ego_future_valid": ((), torch.bool),
}
OPTIONAL = ("flow", "ego_future_valid")  # None, or a tensor as in _SPEC


def _validate(s: Sample, batched: bool, num_cameras: int) -> None:
    where = "Batch" if batched else "Sample"
    src = s.meta if isinstance(s.meta, dict) else (s.meta[0] if s.meta else {})
    origin = f" (from {src.get('source', '?')} {src.get('episode', '')} t0={src.get('t0', '')})"
    bound: dict[str, int] = {"C": num_cameras}
    for name, (dims, dtype) in _SPEC.items():
        v = getattr(s, name)
        if v is None and name in OPTIONAL:
            continue
        if not isinstance(v, torch.Tensor):
            raise ContractError(
                f"{where}.{name} must be a torch.Tensor, got {type(v).__name__}{origin}"
            )
        want = (("B",) if batched else ()) + dims
        if v.dim() != len(want):
            raise ContractError(
                f"{where}.{name} has shape {tuple(v.shape)}; expected dims {want}{origin}"
            )
        for d, n in zip(want, v.shape):
            if isinstance(d, int):
                ok = n == d
            else:
                ok = bound.setdefault(d, int(n)) == n
            if not ok:
                exp = d if isinstance(d, int) else f"{d}={bound[d]}"
                hint = (
                    f"; the rig must have exactly {num_cameras} cameras ({', '.join(CAMERA_NAMES)})"
                    if d == "C"
                    else ""
                )
                raise ContractError(
                    f"{where}.{name} has shape {tuple(v.shape)}: axis {d} is {n}, expected {exp}"
                    f"{hint}{origin}"
                )
        if v.dtype != dtype:
            raise ContractError(f"{where}.{name} has dtype {v.dtype}, expected {dtype}{origin}")
        if v.is_floating_point() and not bool(torch.isfinite(v).all()):
            raise ContractError(
                f"{where}.{name} contains NaN or Inf{origin}; fill padding rows with 0 and mark "
                "them invalid instead"
            )


def collate(samples: list[Sample]) -> Batch:
    """Stack samples into a Batch (all fields must already share shapes; agents are pre-padded)."""
    if not samples:
        raise ContractError("collate got an empty list of samples")
    out = {}
    for f in fields(Sample):
        vals = [getattr(s, f.name) for s in samples]
        if f.name == "meta":
            out[f.name] = vals
        elif f.name in OPTIONAL:
            has = [v is not None for v in vals]
            if any(has) and not all(has):
                raise ContractError(f"collate: some samples carry {f.name} and some do not")
            out[f.name] = torch.stack(vals) if all(has) else None
        else:
            out[f.name] = torch.stack(vals)
    return Batch(**out)


def numpy_to_sample(d: dict[str, np.ndarray], meta: dict | None = None) -> Sample:
    """Build a Sample from a dict of numpy arrays named as the fields (dtypes coerced; a
    one-element value of a 0-d field, e.g. [1], becomes [])."""
    kw = {}
    for name, (dims, dtype) in _SPEC.items():
        v = d.get(name)
        if v is None:
            if name in OPTIONAL:
                kw[name] = None
                continue
            raise ContractError(f"numpy_to_sample: field '{name}' is missing")
        t = torch.as_tensor(np.array(v, copy=True)).to(dtype)
        kw[name] = t.reshape(()) if not dims and t.numel() == 1 else t
    return Sample(**kw, meta=meta or {})
