"""The BEV grid shared by the HD-map raster (data) and the BEV feature map F_b (model).

Layout (as LSS / FIERY): a BEV tensor is ``[..., X, Y]``; index ``i`` along X covers
``x in [x_min + i*res, x_min + (i+1)*res)`` (i = 0 is the rearmost row), index ``j`` along Y
covers ``y in [y_min + j*res, ...)`` (j = 0 is the rightmost column, since y points left).
Frames are ego-centred at t0: metres, x forward, y left.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class BevGrid:
    """Axis-aligned BEV grid. Default: LSS's 100 m x 100 m at 0.5 m (200 x 200)."""

    x_min: float = -50.0
    x_max: float = 50.0
    y_min: float = -50.0
    y_max: float = 50.0
    res: float = 0.5

    def __post_init__(self) -> None:
        for lo, hi, name in ((self.x_min, self.x_max, "x"), (self.y_min, self.y_max, "y")):
            if not hi > lo:
                raise ValueError(f"BevGrid: {name}_max ({hi}) must exceed {name}_min ({lo})")
        if self.res <= 0:
            raise ValueError(f"BevGrid.res must be > 0, got {self.res}")

    @property
    def nx(self) -> int:
        return int(round((self.x_max - self.x_min) / self.res))

    @property
    def ny(self) -> int:
        return int(round((self.y_max - self.y_min) / self.res))

    @property
    def shape(self) -> tuple[int, int]:
        """(X, Y) cell counts."""
        return self.nx, self.ny

    def cell_centres(self) -> tuple[np.ndarray, np.ndarray]:
        """Centres of the cells along x [X] and y [Y], metres."""
        xs = self.x_min + (np.arange(self.nx) + 0.5) * self.res
        ys = self.y_min + (np.arange(self.ny) + 0.5) * self.res
        return xs, ys

    def to_index(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Integer cell index (i, j) of metric points; may be out of range (caller masks)."""
        i = np.floor((np.asarray(x) - self.x_min) / self.res).astype(np.int64)
        j = np.floor((np.asarray(y) - self.y_min) / self.res).astype(np.int64)
        return i, j

    def to_normalised(self, xy):
        """Metric (x, y) [..., 2] -> grid_sample coordinates in [-1, 1] for a [.., X, Y] map.

        ``grid_sample`` reads (w, h) = (last dim, second-last dim) = (Y, X) with
        ``align_corners=False``, so the returned last dim is ordered (y_norm, x_norm).
        Works for numpy arrays and torch tensors.
        """
        xn = (xy[..., 0] - self.x_min) / (self.x_max - self.x_min) * 2 - 1
        yn = (xy[..., 1] - self.y_min) / (self.y_max - self.y_min) * 2 - 1
        stack = np.stack if isinstance(xy, np.ndarray) else _torch_stack
        return stack([yn, xn], -1)


def _torch_stack(xs, dim):
    import torch

    return torch.stack(xs, dim)
