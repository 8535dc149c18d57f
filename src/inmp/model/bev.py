"""Lift-splat (paper §3.1, eq. 1, after LSS): camera features -> one BEV map F_t per frame.

Symbols: ``D`` the discrete depth set ``d_min, d_min + d_step, ... < d_max``; ``pi`` the
softmax distribution over D per feature cell; ``f`` the context feature; ``f_d = pi_d * f``
(eq. 1) the feature of the 3-D point ``p_d``; ``P_t^k`` the frustum point cloud of camera k at
time t. The points of all cameras are pooled (summed) into pillars, i.e. one z slab per BEV cell
of ``inmp.core.grid.BevGrid``, giving ``F_t [C_f, X, Y]``.

Splatting is ``index_add_`` on linear cell indices. The indices depend only on the calibration
(intrinsics, cam_to_ego) and the fixed frustum, so they are computed once per distinct rig (on
CPU, float64) and kept in a bounded LRU cache keyed by the calibration bytes: a fixed rig costs
nothing after the first batch, and per-scene rigs (nuScenes) stay correct per batch element.
"""

from __future__ import annotations

import hashlib
from collections import OrderedDict
from collections.abc import Mapping
from dataclasses import dataclass, field

import torch
from torch import nn

from inmp.core.grid import BevGrid
from inmp.model.backbones import FusedEncoder, ImageEncoder, MapEncoder
from inmp.model.temporal import TemporalFusion


def depth_bins(d_min: float, d_max: float, d_step: float) -> torch.Tensor:
    """The depth set D: ``arange(d_min, d_max, d_step)`` [D] float64 (LSS: 4-45 m at 1 m -> 41)."""
    if not (0 < d_min < d_max and d_step > 0):
        raise ValueError(
            f"depth bounds need 0 < d_min < d_max and d_step > 0, got {d_min, d_max, d_step}"
        )
    return torch.arange(d_min, d_max - 1e-9, d_step, dtype=torch.float64)


def make_frustum(
    image_size: tuple[int, int], feat_size: tuple[int, int], bins: torch.Tensor
) -> torch.Tensor:
    """(u, v, d) of every (depth, feature cell): [D, h, w, 3] float64, pixel units.

    A feature cell covers ``H/h x W/w`` pixels; its point is the centre of that patch in the
    OpenCV convention (pixel centres at integer coordinates).
    """
    (H, W), (h, w) = image_size, feat_size
    u = (torch.arange(w, dtype=torch.float64) + 0.5) * (W / w) - 0.5
    v = (torch.arange(h, dtype=torch.float64) + 0.5) * (H / h) - 0.5
    d, vv, uu = torch.meshgrid(bins, v, u, indexing="ij")
    return torch.stack([uu, vv, d], -1)


def frustum_to_ego(
    frustum: torch.Tensor, intrinsics: torch.Tensor, cam_to_ego: torch.Tensor
) -> torch.Tensor:
    """Unproject the frustum of every camera into the ego frame.

    frustum [D, h, w, 3] (u, v, d); intrinsics [C, 3, 3]; cam_to_ego [C, 4, 4] ->
    points [C, D, h, w, 3] (x, y, z), metres. Computed in the frustum's dtype.
    """
    K = intrinsics.to(frustum)
    T = cam_to_ego.to(frustum)
    uvd = torch.cat([frustum[..., :2] * frustum[..., 2:], frustum[..., 2:]], -1)  # (u d, v d, d)
    cam = torch.einsum("cij,dhwj->cdhwi", torch.linalg.inv(K), uvd)
    return torch.einsum("cij,cdhwj->cdhwi", T[:, :3, :3], cam) + T[:, None, None, None, :3, 3]


def points_to_cells(
    points: torch.Tensor, grid: BevGrid, z_bounds: tuple[float, float]
) -> torch.Tensor:
    """Linear pillar index ``i * Y + j`` of ego-frame points [..., 3] -> [...] int64.

    Points outside the grid or outside ``z_min <= z < z_max`` get the dump index ``X * Y``.
    """
    i = torch.floor((points[..., 0] - grid.x_min) / grid.res).long()
    j = torch.floor((points[..., 1] - grid.y_min) / grid.res).long()
    z = points[..., 2]
    X, Y = grid.shape
    keep = (i >= 0) & (i < X) & (j >= 0) & (j < Y) & (z >= z_bounds[0]) & (z < z_bounds[1])
    return torch.where(keep, i * Y + j, torch.full_like(i, X * Y))


def splat(feats: torch.Tensor, cells: torch.Tensor, num_cells: int) -> torch.Tensor:
    """Sum point features into cells: feats [P, C], cells [P] in [0, num_cells) ->
    [num_cells, C]."""
    return feats.new_zeros(num_cells, feats.shape[1]).index_add_(0, cells, feats)


class LiftSplat(nn.Module):
    """Lift (eq. 1) + splat into pillars, with the per-calibration index cache.

    forward(context [B, T, C, Cf, h, w], depth_logits [B, T, C, D, h, w],
            intrinsics [B, C, 3, 3], cam_to_ego [B, C, 4, 4]) -> F_t maps [B, T, Cf, X, Y].
    The rig is the same for all T frames of a sample (``cam_to_ego`` is camera -> ego at that
    frame's own time); each frame's map is in that frame's ego frame.
    """

    def __init__(
        self,
        grid: BevGrid,
        image_size: tuple[int, int],
        feat_size: tuple[int, int],
        bins: torch.Tensor,
        z_bounds: tuple[float, float] = (-10.0, 10.0),
        cache_size: int = 64,
    ) -> None:
        super().__init__()
        if not z_bounds[0] < z_bounds[1]:
            raise ValueError(f"z_bounds must be (z_min, z_max) with z_min < z_max, got {z_bounds}")
        self.grid = grid
        self.z_bounds = (float(z_bounds[0]), float(z_bounds[1]))
        self.cache_size = int(cache_size)
        # A plain attribute, not a buffer: `.half()` / `.to(device)` must not touch the float64
        # geometry, which is evaluated on CPU once per rig.
        self.frustum = make_frustum(image_size, feat_size, bins.to(torch.float64))
        self._cache: OrderedDict[tuple, torch.Tensor] = OrderedDict()
        self.cache_hits = 0
        self.cache_misses = 0

    @property
    def num_cached(self) -> int:
        """Calibrations whose pillar indices are currently cached (<= cache_size)."""
        return len(self._cache)

    def cells_for_rig(
        self, intrinsics: torch.Tensor, cam_to_ego: torch.Tensor, device: torch.device
    ) -> torch.Tensor:
        """Pillar index of every frustum point of one rig: [C * D * h * w] int64 on ``device``.

        intrinsics [C, 3, 3] and cam_to_ego [C, 4, 4] of one batch element.
        """
        K = intrinsics.detach().to("cpu", torch.float32).contiguous()
        T = cam_to_ego.detach().to("cpu", torch.float32).contiguous()
        digest = hashlib.sha1(K.numpy().tobytes() + T.numpy().tobytes()).hexdigest()
        key = (digest, tuple(K.shape), str(device))
        cells = self._cache.get(key)
        if cells is not None:
            self._cache.move_to_end(key)
            self.cache_hits += 1
            return cells
        self.cache_misses += 1
        pts = frustum_to_ego(self.frustum, K, T)
        cells = points_to_cells(pts, self.grid, self.z_bounds).reshape(-1).to(device)
        self._cache[key] = cells
        while len(self._cache) > self.cache_size:
            self._cache.popitem(last=False)
        return cells

    def forward(
        self,
        context: torch.Tensor,
        depth_logits: torch.Tensor,
        intrinsics: torch.Tensor,
        cam_to_ego: torch.Tensor,
    ) -> torch.Tensor:
        B, T, C, Cf, h, w = context.shape
        D = self.frustum.shape[0]
        if depth_logits.shape != (B, T, C, D, h, w):
            raise ValueError(
                f"depth_logits has shape {tuple(depth_logits.shape)}, "
                f"expected {(B, T, C, D, h, w)} "
                "(the depth bins and feature size must match the frustum)"
            )
        X, Y = self.grid.shape
        # fp32 even under autocast: a pillar sums hundreds of points.
        pi = depth_logits.float().softmax(dim=3)
        f_d = pi.unsqueeze(-1) * context.float().permute(0, 1, 2, 4, 5, 3).unsqueeze(
            3
        )  # [B,T,C,D,h,w,Cf]
        K, T_c2e = intrinsics.detach().cpu(), cam_to_ego.detach().cpu()  # one host copy per batch
        rig_cells = torch.stack(
            [self.cells_for_rig(K[b], T_c2e[b], context.device) for b in range(B)]
        )  # [B, C*D*h*w]
        # One dump cell per frame keeps every index in range; it is sliced off below.
        offsets = torch.arange(B * T, device=context.device).view(B, T, 1) * (X * Y + 1)
        cells = (rig_cells[:, None, :] + offsets).reshape(-1)
        pooled = splat(f_d.reshape(-1, Cf), cells, B * T * (X * Y + 1))
        pooled = pooled.view(B, T, X * Y + 1, Cf)[:, :, : X * Y]
        return pooled.reshape(B, T, X, Y, Cf).permute(0, 1, 4, 2, 3)


_IMAGENET_MEAN = (0.485, 0.456, 0.406)
_IMAGENET_STD = (0.229, 0.224, 0.225)


@dataclass
class BevConfig:
    """Everything that shapes F_b. Defaults are the paper network (LSS geometry, EfficientNet-B0);
    ``conf/model/*.yaml`` sets every field (``bev:``).

    depth: (d_min, d_max, d_step) of the depth set D (d_max exclusive). stride: feature stride
    of the image / flow encoders (8 or 16). context_channels: C of f (and of the flow feature
    f', so the teacher lifts 2C channels). fuse_channels: width of the image / flow fusion
    convs. map_channels: M of the HD map raster; map_stride / map_feature_channels: the map
    encoder (fusion width 2 * map_feature_channels: it runs at grid resolution / map_stride).
    flow_scale: flow in pixels is divided by it before the flow backbone. weights_path: a local
    timm state dict for ``image_backbone``, also loaded into the flow / map backbones that use
    the same architecture. cache_size: calibrations whose pillar indices are kept.
    grad_frames: how many of the newest frames are lifted with autograd (None: all).
    temporal_dilations: the dilations of the temporal fusion's 3x3 convs (one conv each); they
    set how far F_b sees across the warped past frames, so how far a car may move between
    frames and still have its motion seen (``inmp.model.temporal``). temporal_frames: the
    past maps the fusion sees, ``world`` (warped to t0, FIERY's), ``ego`` (unwarped: motion
    relative to the SDV) or ``both`` (``inmp.model.temporal``).
    """

    grid: BevGrid = field(default_factory=BevGrid)
    image_size: tuple[int, int] = (128, 352)
    num_cameras: int = 6
    num_past: int = 5
    depth: tuple[float, float, float] = (4.0, 45.0, 1.0)
    z_bounds: tuple[float, float] = (-10.0, 10.0)
    stride: int = 16
    context_channels: int = 64
    fuse_channels: int = 512
    bev_channels: int = 64
    image_backbone: str = "efficientnet_b0"
    flow_backbone: str = "efficientnet_b0"
    map_backbone: str = "efficientnet_b0"
    use_flow: bool = False
    flow_scale: float = 10.0
    map_channels: int = 4
    map_feature_channels: int = 64
    map_stride: int = 4
    pretrained: bool = False
    weights_path: str | None = None
    channels_last: bool = False
    cache_size: int = 64
    grad_frames: int | None = None
    temporal_dilations: tuple[int, ...] = (1, 1)
    temporal_frames: str = "world"

    def __post_init__(self) -> None:
        if isinstance(self.grid, Mapping):  # from Hydra / YAML
            self.grid = BevGrid(**self.grid)
        self.image_size = tuple(int(v) for v in self.image_size)
        self.depth = tuple(float(v) for v in self.depth)
        self.z_bounds = tuple(float(v) for v in self.z_bounds)
        self.temporal_dilations = tuple(int(v) for v in self.temporal_dilations)
        if not self.temporal_dilations or min(self.temporal_dilations) < 1:
            raise ValueError(
                f"BevConfig.temporal_dilations must be >= 1 each, got {self.temporal_dilations}"
            )
        H, W = self.image_size
        if H % self.stride or W % self.stride:
            raise ValueError(
                f"BevConfig.image_size {self.image_size} must be divisible by stride {self.stride}"
            )
        if self.num_past < 1 or self.num_cameras < 1:
            raise ValueError("BevConfig.num_past and num_cameras must be >= 1")

    @property
    def feat_size(self) -> tuple[int, int]:
        return self.image_size[0] // self.stride, self.image_size[1] // self.stride

    @property
    def lifted_channels(self) -> int:
        """Channels of each F_t: C, or 2C for the teacher (f' concatenated to f)."""
        return self.context_channels * (2 if self.use_flow else 1)


class BevEncoder(nn.Module):
    """Paper §3.1 end to end: images (+ flow for the teacher) + HD map -> F_b.

    forward(images [B, T, C, 3, H, W] uint8, intrinsics [B, C, 3, 3], cam_to_ego [B, C, 4, 4],
            ego_past_poses [B, T, 4, 4], hd_map [B, M, Hb, Wb], flow [B, T, C, 2, H, W] | None)
        -> F_b [B, bev_channels, X, Y] in the t0 ego frame (layout of ``inmp.core.grid``).
    """

    def __init__(self, cfg: BevConfig) -> None:
        super().__init__()
        self.cfg = cfg
        bins = depth_bins(*cfg.depth)

        def same(name: str) -> str | None:  # one checkpoint fits every backbone of its architecture
            return cfg.weights_path if name == cfg.image_backbone else None

        self.image_encoder = ImageEncoder(
            cfg.image_backbone,
            cfg.stride,
            cfg.context_channels,
            len(bins),
            cfg.fuse_channels,
            cfg.pretrained,
            cfg.weights_path,
        )
        self.flow_encoder = (
            FusedEncoder(
                cfg.flow_backbone,
                2,
                cfg.stride,
                cfg.context_channels,
                cfg.fuse_channels,
                cfg.pretrained,
                same(cfg.flow_backbone),
            )
            if cfg.use_flow
            else None
        )
        self.map_encoder = MapEncoder(
            cfg.map_backbone,
            cfg.map_channels,
            cfg.map_stride,
            cfg.map_feature_channels,
            2 * cfg.map_feature_channels,
            cfg.grid.shape,
            cfg.pretrained,
            same(cfg.map_backbone),
        )
        self.lift_splat = LiftSplat(
            cfg.grid, cfg.image_size, cfg.feat_size, bins, cfg.z_bounds, cfg.cache_size
        )
        self.temporal = TemporalFusion(
            cfg.grid,
            cfg.lifted_channels,
            cfg.num_past,
            cfg.map_feature_channels,
            cfg.bev_channels,
            cfg.temporal_dilations,
            cfg.temporal_frames,
        )
        self.register_buffer(
            "mean", torch.tensor(_IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False
        )
        self.register_buffer("std", torch.tensor(_IMAGENET_STD).view(1, 3, 1, 1), persistent=False)
        if cfg.channels_last:
            self.to(memory_format=torch.channels_last)

    def _check(
        self,
        images: torch.Tensor,
        intrinsics: torch.Tensor,
        cam_to_ego: torch.Tensor,
        ego_past_poses: torch.Tensor,
        hd_map: torch.Tensor,
        flow: torch.Tensor | None,
    ) -> None:
        cfg = self.cfg
        if images.dim() != 6 or images.dtype != torch.uint8:
            raise ValueError(
                f"images must be [B, T, C, 3, H, W] uint8, got {tuple(images.shape)} {images.dtype}"
            )
        B, T, C, _, H, W = images.shape
        if C != cfg.num_cameras:
            raise ValueError(
                f"images have {C} cameras, the model was built for {cfg.num_cameras} "
                "(BevConfig.num_cameras)"
            )
        if (H, W) != cfg.image_size:
            raise ValueError(
                f"images are {H}x{W}, the model was built for {cfg.image_size}; "
                "set BevConfig.image_size to the data's image size"
            )
        if T != cfg.num_past:
            raise ValueError(
                f"images have T={T} frames, the model was built for num_past={cfg.num_past}"
            )
        for name, v, want in (
            ("intrinsics", intrinsics, (B, C, 3, 3)),
            ("cam_to_ego", cam_to_ego, (B, C, 4, 4)),
            ("ego_past_poses", ego_past_poses, (B, T, 4, 4)),
        ):
            if tuple(v.shape) != want:
                raise ValueError(
                    f"{name} has shape {tuple(v.shape)}, expected {want} to match images"
                )
        if hd_map.shape[1] != cfg.map_channels:
            raise ValueError(
                f"hd_map has {hd_map.shape[1]} channels, "
                f"the model expects map_channels={cfg.map_channels}"
            )
        if cfg.use_flow and flow is None:
            raise ValueError(
                "use_flow=True (teacher) but flow is None; set data.flow=true so batches carry flow"
            )
        if cfg.use_flow and flow.shape[:3] + flow.shape[4:] != images.shape[:3] + images.shape[4:]:
            raise ValueError(
                f"flow has shape {tuple(flow.shape)}, expected [B, T, C, 2, H, W] matching images"
            )

    def _layout(self, x: torch.Tensor) -> torch.Tensor:
        return x.contiguous(memory_format=torch.channels_last) if self.cfg.channels_last else x

    def frame_maps(
        self,
        images: torch.Tensor,
        intrinsics: torch.Tensor,
        cam_to_ego: torch.Tensor,
        flow: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The per-frame BEV maps F_t [B, T, Cl, X, Y], each in its own frame's ego frame, and
        the newest frame's depth logits [B, C, D, h, w] (for depth supervision).

        With ``grad_frames`` = k, only the k newest frames are lifted with autograd; older ones
        go through the same (shared) backbone without it, as BEVDet4D / SOLOFusion do for
        history frames. Backward then costs k / T of the full one; values are unchanged.
        """
        T, k = images.shape[1], self.cfg.grad_frames
        if k is None or k >= T or not torch.is_grad_enabled():
            return self._frame_maps(images, intrinsics, cam_to_ego, flow)
        with torch.no_grad():
            old, _ = self._frame_maps(
                images[:, : T - k],
                intrinsics,
                cam_to_ego,
                None if flow is None else flow[:, : T - k],
            )
        new, depth = self._frame_maps(
            images[:, T - k :], intrinsics, cam_to_ego, None if flow is None else flow[:, T - k :]
        )
        return torch.cat([old, new], 1), depth

    def _frame_maps(
        self,
        images: torch.Tensor,
        intrinsics: torch.Tensor,
        cam_to_ego: torch.Tensor,
        flow: torch.Tensor | None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        B, T, C, _, H, W = images.shape
        x = (images.reshape(B * T * C, 3, H, W).float() / 255.0 - self.mean) / self.std
        f, logits = self.image_encoder(self._layout(x))
        if self.flow_encoder is not None:
            f_flow = self.flow_encoder(
                self._layout(flow.reshape(B * T * C, 2, H, W) / self.cfg.flow_scale)
            )
            f = torch.cat([f, f_flow], 1)  # §3.1: f' concatenated with f before the lift
        h, w = f.shape[-2:]
        if (h, w) != self.cfg.feat_size:
            raise ValueError(f"backbone gives {h}x{w} features, expected {self.cfg.feat_size}")
        logits = logits.reshape(B, T, C, -1, h, w)
        maps = self.lift_splat(f.reshape(B, T, C, -1, h, w), logits, intrinsics, cam_to_ego)
        return maps, logits[:, -1]

    def forward(
        self,
        images: torch.Tensor,
        intrinsics: torch.Tensor,
        cam_to_ego: torch.Tensor,
        ego_past_poses: torch.Tensor,
        hd_map: torch.Tensor,
        flow: torch.Tensor | None = None,
        return_depth: bool = False,
    ) -> torch.Tensor | tuple[torch.Tensor, torch.Tensor]:
        """F_b, or (F_b, t0 depth logits [B, C, D, h, w]) with ``return_depth``."""
        self._check(images, intrinsics, cam_to_ego, ego_past_poses, hd_map, flow)
        maps, depth = self.frame_maps(
            images, intrinsics, cam_to_ego, flow if self.cfg.use_flow else None
        )
        map_feat = self.map_encoder(self._layout(hd_map.float()))
        F_b = self.temporal(maps, ego_past_poses, map_feat)
        return (F_b, depth) if return_depth else F_b
