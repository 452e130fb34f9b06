"""Augmentations (spec §6): an image flip (image, depth maps and K' together) and a whole-scene
rotation/flip of the grid frame (lifted points and GT together)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Augment:
    """Augmentation settings; ``Augment.off()`` for validation and evaluation."""

    image_flip: float = 0.5  # probability of a horizontal flip of all six images
    bev_rotation: float = 22.5  # degrees: rotation about z drawn from U(-a, a)
    bev_flip: float = 0.5  # probability of mirroring y (left <-> right)

    @classmethod
    def off(cls) -> Augment:
        return cls(0.0, 0.0, 0.0)

    @property
    def enabled(self) -> bool:
        return bool(self.image_flip or self.bev_rotation or self.bev_flip)


# --- augmentation geometry -------------------------------------------------------------------------
def image_flip_matrix(final_dim) -> np.ndarray:
    """F with ``K'_flipped = F K'``: u -> fW - u (pixel column c -> fW - 1 - c), v unchanged."""
    return np.array([[-1.0, 0.0, final_dim[1]], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])


def bev_augmentation(angle_degrees: float, flip_y: bool) -> np.ndarray:
    """4x4 ``A`` applied to grid-frame points, ``p' = A p``: mirror y (when asked), then rotate about z."""
    a = math.radians(angle_degrees)
    rot = np.eye(4)
    rot[:2, :2] = [[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]]
    flip = np.diag([1.0, -1.0 if flip_y else 1.0, 1.0, 1.0])
    return rot @ flip


def warp_grid(grids: np.ndarray, aug: np.ndarray, grid) -> np.ndarray:
    """Ground truth under the BEV augmentation: cell (i, j) of the result takes the source cell that
    contains ``inv(A)`` of its centre (0 outside the grid). (n, H, W) -> (n, H, W), same dtype.

    For a y-flip of a grid symmetric in y this is the exact mirror ``grids[:, :, ::-1]``; for a
    rotation it is the nearest-cell resampling of the cell-centre rule.
    """
    (xmin, _, dx), (ymin, _, dy) = grid.xbound, grid.ybound
    n, h, w = grids.shape
    x, y = grid.cell_centres()  # (h,), (w,): the grids are of this grid
    xx, yy = x[:, None], y[None, :]  # broadcast to the (H, W) centres
    inv = np.linalg.inv(aug)
    sx = inv[0, 0] * xx + inv[0, 1] * yy + inv[0, 3]
    sy = inv[1, 0] * xx + inv[1, 1] * yy + inv[1, 3]
    si = np.floor((sx - xmin) / dx).astype(np.int64)
    sj = np.floor((sy - ymin) / dy).astype(np.int64)
    inside = (si >= 0) & (si < h) & (sj >= 0) & (sj < w)
    # one gather of flat source cells from the grids with a zero cell appended (index h * w: outside);
    # 2-4x faster than a boolean-masked gather into a zeroed grid at 64 x 64 to 200 x 200 (issue 32)
    source = np.where(inside, si * w + sj, h * w).ravel()  # (H * W,)
    padded = np.zeros((n, h * w + 1), grids.dtype)
    padded[:, :-1] = grids.reshape(n, h * w)
    return np.take(padded, source, axis=1).reshape(n, h, w)
