"""timm backbones for the image, flow and map encoders (paper §3.1, §4.1: EfficientNet-B0).

Every encoder is a timm model built with ``features_only=True`` whose two feature levels at
reductions ``stride`` and ``2 * stride`` are fused LSS-style (upsample the deeper level, concat,
two 3x3 convs), then projected by a 1x1 conv. No weights are downloaded unless ``pretrained``;
``weights_path`` loads a local timm state dict instead (a classification checkpoint works: its
head keys are ignored, and a 3-channel stem is adapted to the flow / map input channels).
"""

from __future__ import annotations

from pathlib import Path

import timm
import torch
import torch.nn.functional as F
from timm.models import adapt_input_conv
from torch import nn


class WeightsError(ValueError):
    """A ``weights_path`` that is missing or does not fit the backbone."""


def _conv_bn_relu(cin: int, cout: int, k: int = 3) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(cin, cout, k, padding=k // 2, bias=False),
        nn.BatchNorm2d(cout),
        nn.ReLU(inplace=True),
    )


def load_backbone_weights(model: nn.Module, path: str | Path, in_chans: int) -> None:
    """Load a local timm state dict into a (pruned) timm model, strict on the model's keys.

    Keys the trunk lacks (a classifier head) are ignored; a trunk key missing from the file or a
    shape that differs (other than the stem's input channels, adapted with timm's
    ``adapt_input_conv``) raises ``WeightsError``.
    """
    path = Path(path)
    if not path.is_file():
        raise WeightsError(
            f"weights_path '{path}' does not exist; point model.weights_path at a local timm "
            "state-dict file or set it to null"
        )
    state = torch.load(path, map_location="cpu", weights_only=True)
    for wrapper in ("state_dict", "model"):
        if isinstance(state, dict) and isinstance(state.get(wrapper), dict):
            state = state[wrapper]
    own = model.state_dict()
    missing = [k for k in own if k not in state]
    if missing:
        raise WeightsError(
            f"weights_path '{path}' lacks {len(missing)} of {len(own)} backbone keys (first: "
            f"{missing[:3]}); it was saved for another architecture than this backbone"
        )
    picked = {}
    for k, v in own.items():
        w = state[k]
        if (
            w.shape != v.shape
            and w.dim() == 4
            and w.shape[0] == v.shape[0]
            and v.shape[1] == in_chans
        ):
            w = adapt_input_conv(in_chans, w)
        if w.shape != v.shape:
            raise WeightsError(
                f"weights_path '{path}': key '{k}' has shape {tuple(w.shape)}, the backbone "
                f"expects {tuple(v.shape)}"
            )
        picked[k] = w
    model.load_state_dict(picked, strict=True)


def create_trunk(
    name: str,
    in_chans: int,
    stride: int,
    pretrained: bool = False,
    weights_path: str | Path | None = None,
) -> tuple[nn.Module, tuple[int, int]]:
    """A timm ``features_only`` trunk returning the levels at reductions (stride, 2*stride).

    Returns the trunk and the channel counts of those two levels.
    """
    if not timm.is_model(name):
        raise ValueError(f"unknown timm backbone '{name}'; pick one of timm.list_models()")
    probe = timm.create_model(name, pretrained=False, features_only=True, in_chans=in_chans)
    reductions = probe.feature_info.reduction()
    if stride not in reductions or 2 * stride not in reductions:
        raise ValueError(
            f"backbone '{name}' has feature reductions {reductions}; stride {stride} needs both "
            f"{stride} and {2 * stride}"
        )
    # The deepest level at each reduction (some trunks have two at the same one).
    lo = max(i for i, r in enumerate(reductions) if r == stride)
    hi = max(i for i, r in enumerate(reductions) if r == 2 * stride)
    # feature_cls="getter" prunes the stages after `hi`; timm's default feature classes for
    # EfficientNet / MobileNetV3 run every block (wasted compute, BatchNorm on 1x1 maps).
    trunk = timm.create_model(
        name,
        pretrained=pretrained,
        features_only=True,
        feature_cls="getter",
        in_chans=in_chans,
        out_indices=(lo, hi),
    )
    if weights_path is not None:
        load_backbone_weights(trunk.model, weights_path, in_chans)
    chans = trunk.feature_info.channels()
    return trunk, (chans[0], chans[1])


class FusedEncoder(nn.Module):
    """timm trunk + LSS-style two-level fusion: [N, in_chans, H, W] -> [N, out_ch, H/s, W/s].

    The output is linear (1x1 conv), so callers can split it into logits and features.
    """

    def __init__(
        self,
        name: str,
        in_chans: int,
        stride: int,
        out_ch: int,
        fuse_ch: int,
        pretrained: bool = False,
        weights_path: str | Path | None = None,
    ) -> None:
        super().__init__()
        self.trunk, (c_lo, c_hi) = create_trunk(name, in_chans, stride, pretrained, weights_path)
        self.fuse = nn.Sequential(
            _conv_bn_relu(c_lo + c_hi, fuse_ch), _conv_bn_relu(fuse_ch, fuse_ch)
        )
        self.head = nn.Conv2d(fuse_ch, out_ch, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        lo, hi = self.trunk(x)
        # size=, not scale_factor=: odd sizes make ceil(H/2s)*2 differ from ceil(H/s).
        hi = F.interpolate(hi, size=lo.shape[-2:], mode="bilinear", align_corners=False)
        return self.head(self.fuse(torch.cat([lo, hi], 1)))


class ImageEncoder(nn.Module):
    """Image backbone of §3.1: per feature cell the context f [C] and depth logits [D].

    images [N, 3, H, W] (normalised float) -> (f [N, C, H/s, W/s], logits [N, D, H/s, W/s]).
    """

    def __init__(
        self,
        name: str,
        stride: int,
        context_ch: int,
        depth_bins: int,
        fuse_ch: int,
        pretrained: bool = False,
        weights_path: str | Path | None = None,
    ) -> None:
        super().__init__()
        self.depth_bins = depth_bins
        self.net = FusedEncoder(
            name, 3, stride, depth_bins + context_ch, fuse_ch, pretrained, weights_path
        )

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        out = self.net(x)
        return out[:, self.depth_bins :], out[:, : self.depth_bins]


class MapEncoder(nn.Module):
    """Map backbone of §3.1: HD map M_t0 [B, M, Hb, Wb] -> F_m [B, out_ch, X, Y].

    The raster shares the BEV layout (rows along x, columns along y), so resizing to the grid
    shape keeps cells aligned whatever its resolution.
    """

    def __init__(
        self,
        name: str,
        map_channels: int,
        stride: int,
        out_ch: int,
        fuse_ch: int,
        grid_shape: tuple[int, int],
        pretrained: bool = False,
        weights_path: str | Path | None = None,
    ) -> None:
        super().__init__()
        self.grid_shape = tuple(grid_shape)
        self.net = FusedEncoder(
            name, map_channels, stride, out_ch, fuse_ch, pretrained, weights_path
        )

    def forward(self, hd_map: torch.Tensor) -> torch.Tensor:
        out = self.net(hd_map)
        return F.interpolate(out, size=self.grid_shape, mode="bilinear", align_corners=False)
