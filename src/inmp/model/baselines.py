"""The planners INMP is compared with (paper §4.3, Table 3) and an ego-status floor.

- ``CilNet``, CIL (Codevilla et al. 2018): a CNN on the front image at t0 plus the ego speed
  (an MLP), a joint layer, then one output branch per high-level command; ``Batch.command``
  picks the branch.
- ``VtpNet``, VTP (Cai et al. 2019): the same CNN on each of the T past front frames, an LSTM
  over the per-frame features, its last state joined with the speed, command branches.
- ``EgoMlpNet``: an MLP on the ego's past states, its speed and the one-hot command, no
  cameras: the floor that shows whether a camera planner uses its images (on nuScenes such a
  planner matches camera planners in open-loop L2, arXiv 2312.03031). ``route=True`` adds the
  route ahead (every ``route_stride``-th point of each of its R lanes), which INMP's E_g reads
  too: the ego-status floor of a planner that knows where its lanes go.

Every network returns F future waypoints (x, y) [B, F, 2] in the t0 ego frame. The paper's CIL
outputs controls (steer, throttle, brake); here all planners output waypoints so that one
closed-loop tracker drives them all and open-loop L2 compares like with like. Heading is not
regressed: it is the direction between consecutive waypoints (``inmp.metrics.headings_from_xy``).

Output parametrisation: a head regresses F per-step displacements in units of ``step_scale``
metres (about the distance driven in one 0.5 s step at highway speed) and the waypoints are
their cumulative sum, so every regression target is O(1) whatever the horizon; positions and
speeds enter divided by ``scale`` (m, m/s).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from timm.data import IMAGENET_DEFAULT_MEAN, IMAGENET_DEFAULT_STD
from torch import nn

from inmp.core.sample import COMMANDS
from inmp.model.backbones import create_trunk

NUM_COMMANDS = len(COMMANDS)


@dataclass
class BaselineConfig:
    """Hyper-parameters of the baseline networks (the ``baseline`` config block).

    name: cil | vtp | ego_mlp. backbone / stride: the timm trunk of the front-camera CNN and the
    reduction of its shallower pooled level (the deeper one is 2 * stride). feat_dim: the image
    feature per frame. speed_dim: the speed MLP's output. hidden: the joint layer (and the VTP
    LSTM / ego MLP width). branch_hidden: the hidden layer of each command branch. future: F.
    num_past: T (the ego MLP's input length). image_size: [H, W] the CNN is built for. scale,
    step_scale: input / output units (module docstring). dropout: inside the output heads.
    route: the ego MLP also reads ``Batch.route`` [B, R, P, 2]; route_shape: its (R, P) (the
    data's ``window.route_branches`` / ``route_points``); route_stride: the points it keeps.
    """

    name: str = "cil"
    backbone: str = "mobilenetv3_small_100"
    stride: int = 16
    feat_dim: int = 128
    speed_dim: int = 32
    hidden: int = 128
    branch_hidden: int = 64
    future: int = 8
    num_past: int = 5
    image_size: tuple[int, int] = (64, 176)
    scale: float = 10.0
    step_scale: float = 10.0
    dropout: float = 0.0
    route: bool = False
    route_shape: tuple[int, int] = (3, 20)  # the data's WindowConfig defaults
    route_stride: int = 4

    def __post_init__(self) -> None:
        self.image_size = tuple(int(v) for v in self.image_size)
        self.route_shape = tuple(int(v) for v in self.route_shape)
        if self.route_stride < 1:
            raise ValueError(f"baseline.route_stride must be >= 1, got {self.route_stride}")
        if self.name not in BASELINES:
            raise ValueError(
                f"baseline.name={self.name!r} is unknown; use one of {sorted(BASELINES)}"
            )


def _mlp(cin: int, hidden: int, cout: int, dropout: float = 0.0) -> nn.Sequential:
    return nn.Sequential(
        nn.Linear(cin, hidden), nn.ReLU(inplace=True), nn.Dropout(dropout), nn.Linear(hidden, cout)
    )


def waypoints(raw: torch.Tensor, step_scale: float) -> torch.Tensor:
    """Head output [B, F * 2] -> waypoints [B, F, 2]: the cumulative sum of scaled steps."""
    return (raw.view(raw.shape[0], -1, 2) * step_scale).cumsum(1)


def check_input(name: str, v: torch.Tensor, want: tuple, hint: str) -> None:
    """Raise ValueError naming ``name`` when ``v``'s shape differs from ``want`` (None = any)."""
    if v.dim() != len(want) or any(w is not None and w != n for w, n in zip(want, v.shape)):
        raise ValueError(f"{name} has shape {tuple(v.shape)}, expected {want}; {hint}")


class FrontCnn(nn.Module):
    """Front-camera perception: uint8 images [N, 3, H, W] -> features [N, feat_dim].

    A timm trunk (``create_trunk``, no pretrained weights) whose two deepest kept levels are
    globally average-pooled, concatenated and projected.
    """

    def __init__(self, cfg: BaselineConfig) -> None:
        super().__init__()
        self.image_size = cfg.image_size
        self.trunk, (c_lo, c_hi) = create_trunk(cfg.backbone, 3, cfg.stride)
        self.proj = nn.Sequential(nn.Linear(c_lo + c_hi, cfg.feat_dim), nn.ReLU(inplace=True))
        self.register_buffer(
            "mean", torch.tensor(IMAGENET_DEFAULT_MEAN).view(1, 3, 1, 1), persistent=False
        )
        self.register_buffer(
            "std", torch.tensor(IMAGENET_DEFAULT_STD).view(1, 3, 1, 1), persistent=False
        )

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        check_input(
            "front images",
            images,
            (None, 3, *self.image_size),
            "set model.bev.image_size to the data's image_size",
        )
        x = (images.float() / 255.0 - self.mean) / self.std
        lo, hi = self.trunk(x)
        return self.proj(torch.cat([lo.mean((-2, -1)), hi.mean((-2, -1))], 1))


class CommandBranches(nn.Module):
    """One MLP head per high-level command: h [B, D], command [B] -> waypoints [B, F, 2].

    All heads run and the commanded one is gathered, so every parameter is in the graph (DDP
    needs no unused-parameter search) and the gradient reaches only the commanded head.
    """

    def __init__(
        self, cin: int, hidden: int, future: int, step_scale: float, dropout: float = 0.0
    ) -> None:
        super().__init__()
        self.future, self.step_scale = future, step_scale
        self.heads = nn.ModuleList(
            _mlp(cin, hidden, future * 2, dropout) for _ in range(NUM_COMMANDS)
        )

    def branch(self, h: torch.Tensor, k: int) -> torch.Tensor:
        """Waypoints [B, F, 2] of head ``k`` (COMMANDS[k]) for every sample."""
        return waypoints(self.heads[k](h), self.step_scale)

    def forward(self, h: torch.Tensor, command: torch.Tensor) -> torch.Tensor:
        check_command(command, h.shape[0])
        every = torch.stack([self.branch(h, k) for k in range(NUM_COMMANDS)], 1)  # [B, K, F, 2]
        idx = command.long().view(-1, 1, 1, 1).expand(-1, 1, self.future, 2)
        return every.gather(1, idx).squeeze(1)


def check_command(command: torch.Tensor, B: int) -> None:
    """Check the route command: int [B] with values in [0, NUM_COMMANDS)."""
    check_input("command", command, (B,), "one int per sample")
    if command.numel() and (int(command.min()) < 0 or int(command.max()) >= NUM_COMMANDS):
        raise ValueError(
            f"command values must be in [0, {NUM_COMMANDS}) = {COMMANDS}, got "
            f"{command.unique().tolist()}"
        )


class SpeedMlp(nn.Module):
    """Measurement module of CIL: ego speed [B] (m/s) -> [B, speed_dim]."""

    def __init__(self, cfg: BaselineConfig) -> None:
        super().__init__()
        self.scale = cfg.scale
        self.net = nn.Sequential(_mlp(1, cfg.speed_dim, cfg.speed_dim), nn.ReLU(inplace=True))

    def forward(self, speed: torch.Tensor) -> torch.Tensor:
        return self.net(speed.float().view(-1, 1) / self.scale)


class CilNet(nn.Module):
    """CIL: front image at t0 + speed -> joint -> commanded branch -> [B, F, 2]."""

    def __init__(self, cfg: BaselineConfig, visual_dim: int | None = None) -> None:
        super().__init__()
        self.cnn, self.speed = FrontCnn(cfg), SpeedMlp(cfg)
        vis = cfg.feat_dim if visual_dim is None else visual_dim
        self.joint = nn.Sequential(
            nn.Linear(vis + cfg.speed_dim, cfg.hidden), nn.ReLU(inplace=True)
        )
        self.branches = CommandBranches(
            cfg.hidden, cfg.branch_hidden, cfg.future, cfg.step_scale, cfg.dropout
        )

    def embed(
        self, images: torch.Tensor, ego_past: torch.Tensor, ego_speed: torch.Tensor
    ) -> torch.Tensor:
        """The joint feature [B, hidden] the branches read; images [B, T, C, 3, H, W]."""
        check_input(
            "images", images, (None, None, None, 3, None, None), "expected [B, T, C, 3, H, W]"
        )
        front = images[:, -1, 0]  # CAM_FRONT at t0
        return self.joint(torch.cat([self.cnn(front), self.speed(ego_speed)], 1))

    def forward(
        self,
        images: torch.Tensor,
        ego_past: torch.Tensor,
        ego_speed: torch.Tensor,
        command: torch.Tensor,
        route: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """``route`` is accepted for a uniform signature and never read."""
        return self.branches(self.embed(images, ego_past, ego_speed), command)


class VtpNet(CilNet):
    """VTP: CNN per past front frame -> LSTM over time, last state + speed -> joint -> branch."""

    def __init__(self, cfg: BaselineConfig) -> None:
        super().__init__(cfg, visual_dim=cfg.hidden)
        self.lstm = nn.LSTM(cfg.feat_dim, cfg.hidden, batch_first=True)

    def embed(
        self, images: torch.Tensor, ego_past: torch.Tensor, ego_speed: torch.Tensor
    ) -> torch.Tensor:
        check_input(
            "images", images, (None, None, None, 3, None, None), "expected [B, T, C, 3, H, W]"
        )
        B, T = images.shape[:2]
        front = images[:, :, 0].reshape(B * T, *images.shape[-3:])  # CAM_FRONT, oldest first
        seq, _ = self.lstm(self.cnn(front).view(B, T, -1))
        return self.joint(torch.cat([seq[:, -1], self.speed(ego_speed)], 1))


class EgoMlpNet(nn.Module):
    """Ego status: [ego_past (x, y, yaw) x T, speed, one-hot command (, route)] -> MLP ->
    [B, F, 2]. Route points enter as (x / (10 scale), y / scale): ~100 m ahead, ~10 m across."""

    def __init__(self, cfg: BaselineConfig) -> None:
        super().__init__()
        self.cfg = cfg
        R, P = cfg.route_shape
        cin = cfg.num_past * 3 + 1 + NUM_COMMANDS
        cin += R * len(range(0, P, cfg.route_stride)) * 2 if cfg.route else 0
        self.net = nn.Sequential(
            nn.Linear(cin, cfg.hidden),
            nn.ReLU(inplace=True),
            _mlp(cfg.hidden, cfg.hidden, cfg.future * 2, cfg.dropout),
        )

    def forward(
        self,
        images: torch.Tensor | None,
        ego_past: torch.Tensor,
        ego_speed: torch.Tensor,
        command: torch.Tensor,
        route: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """``images`` is accepted for a uniform signature and never read; ``route`` [B, R, P, 2]
        is read iff ``cfg.route``."""
        c = self.cfg
        B = ego_past.shape[0]
        check_input(
            "ego_past",
            ego_past,
            (B, c.num_past, 3),
            "baseline num_past comes from model.bev.num_past: set it to data.window.past",
        )
        check_command(command, B)
        pos = ego_past[..., :2] / c.scale
        x = torch.cat([pos, ego_past[..., 2:3]], -1).flatten(1)
        x = torch.cat(
            [
                x,
                ego_speed.float().view(B, 1) / c.scale,
                F.one_hot(command.long(), NUM_COMMANDS).float(),
            ],
            1,
        )
        if c.route:
            x = torch.cat([x, self.route_features(route)], 1)
        return waypoints(self.net(x), c.step_scale)

    def route_features(self, route: torch.Tensor | None) -> torch.Tensor:
        """route [B, R, P, 2] -> [B, R * ceil(P / route_stride) * 2], scaled."""
        c = self.cfg
        if route is None:
            raise ValueError("baseline.route=true reads Batch.route, but none was given")
        check_input(
            "route",
            route,
            (None, *c.route_shape, 2),
            "baseline.route_shape comes from data.window.route_branches / route_points",
        )
        pts = route[:, :, :: c.route_stride].float()
        scale = pts.new_tensor([10.0 * c.scale, c.scale])
        return (pts / scale).flatten(1)


def extrapolate_padded_past(
    ego_past: torch.Tensor, ego_speed: torch.Tensor, padded: torch.Tensor, dt: float
) -> torch.Tensor:
    """ego_past [B, T, 3] whose first ``padded`` [B] frames only repeat the next one -> those
    frames extrapolated backwards at the present speed [B] along the next frame's heading.

    The closed loop pads an episode's first 2 s by repeating its first frame (a static past,
    ``inmp.closed_loop.observation``), which no training window shows: a car at 25 m/s that
    stood still 2 s ago. An ego-status planner reads that as a hard acceleration (it drove off
    the road in 40 of 40 episodes); extrapolated, its past is what it would have been.
    """
    out = ego_past.clone()
    for t in range(ego_past.shape[1] - 2, -1, -1):
        m = padded > t
        yaw = out[m, t + 1, 2]
        back = dt * ego_speed[m].to(out.dtype)[:, None] * torch.stack([yaw.cos(), yaw.sin()], -1)
        out[m, t, :2] = out[m, t + 1, :2] - back
        out[m, t, 2] = yaw
    return out


BASELINES: dict[str, type[nn.Module]] = {"cil": CilNet, "vtp": VtpNet, "ego_mlp": EgoMlpNet}


def build_baseline(cfg: BaselineConfig) -> nn.Module:
    """The network named ``cfg.name``; call it as
    ``net(images, ego_past, ego_speed, command, route)``."""
    return BASELINES[cfg.name](cfg)
