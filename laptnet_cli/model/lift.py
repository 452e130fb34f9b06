"""The lift: feature cells -> 3D points in the grid frame -> BEV cells (spec §6).

One function per way of placing points, both returning the same :class:`LiftIndex`:

- :func:`lidar_lift_indices` (LAPTNet): one point per feature cell, at the cell's pooled LiDAR
  depth, dropped where that depth is 0. Training, evaluation and ``laptnet coverage`` all use it,
  so what the model sees and what coverage counts cannot drift apart.
- :func:`frustum_lift_indices` (LSS): one point per feature cell and depth bin, at the bin's
  depth, with no LiDAR. Its rays go through the cell centres (``frustum="centres"``, the same rays
  as the LiDAR lift) or through LSS's own pixels (``frustum="lss"``: ``linspace(0, fW - 1, w)`` by
  ``linspace(0, fH - 1, h)``, Philion & Fidler's ``create_frustum``), up to d/2 pixels from them.

A feature cell (r, c) at factor d is the pixel rectangle ``[c*d, (c+1)*d) x [r*d, (r+1)*d)``; its
ray goes through the centre ``((c+0.5)*d, (r+0.5)*d)``: ``p_cam = depth * inv(K') @ (u, v, 1)``,
``p_grid = grid_from_cam @ p_cam``, cell ``(i, j) = (floor((x-xmin)/dx), floor((y-ymin)/dy))``,
kept when ``0 <= i < H``, ``0 <= j < W`` and ``zmin <= z < zmax``.

The geometry runs in float32 (float64 when any input is float64), never in half precision and
never under autocast: at 50 m a bf16 coordinate is off by up to 0.25 m, half a grid cell. float32
moves a point by micrometres, which changes a cell only for points that close to a cell edge;
pass float64 inputs where the contract's float64 evaluation must hold exactly (``coverage``).
Whole-scene augmentations (rotation about z, y flip) are a per-sample 4x4 ``bev_aug`` applied
after ``grid_from_cam``; a caller may equally fold it into ``grid_from_cam`` itself.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import Tensor

from laptnet_cli.conventions import DEFAULT_ZBOUND, FRUSTUM_CHOICES

#: LSS depth bins: (min, max, step) in metres -> depths 4, 5, ..., 44 (41 bins, as ``arange``).
DEFAULT_DEPTH_BINS = (4.0, 45.0, 1.0)


@dataclass(frozen=True)
class LiftIndex:
    """Which feature cells are kept and where they land.

    feature_index (P,) int64: flat index of each kept point into the flattened feature array,
    (B*N*h*w) for the LiDAR lift, (B*N*D*h*w) for the frustum lift (bins before rows).
    bev_index (P,) int64: its flat BEV cell ``b*H*W + i*W + j``.
    points (P, 3): the point in the grid frame (after ``bev_aug``), float32 or float64.
    """

    feature_index: Tensor
    bev_index: Tensor
    points: Tensor
    batch: int
    H: int
    W: int

    @property
    def num_cells(self) -> int:
        """B*H*W, the length of the flattened BEV grid that bev_index points into."""
        return self.batch * self.H * self.W

    def counts(self) -> Tensor:
        """Points per BEV cell (B, H, W) int64: what ``laptnet coverage`` records."""
        return torch.bincount(self.bev_index, minlength=self.num_cells).view(self.batch, self.H, self.W)


def grid_size(bound: Sequence[float]) -> int:
    """Cells along one axis of a (min, max, step) bound."""
    lo, hi, step = (float(v) for v in bound[:3])
    return round((hi - lo) / step)


def num_depth_bins(depth_bins: Sequence[float]) -> int:
    """Bins of a (min, max, step) depth range, as many as ``arange(min, max, step)`` gives."""
    lo, hi, step = (float(v) for v in depth_bins)
    if step <= 0 or hi <= lo:
        raise ValueError(f"depth_bins: need MIN < MAX and STEP > 0, got {tuple(depth_bins)}")
    return math.ceil((hi - lo) / step - 1e-9)


def depth_bin_values(depth_bins: Sequence[float], device=None, dtype=torch.float32) -> Tensor:
    """The depth of every bin (D,): ``min + k*step`` (LSS places bin k at that depth)."""
    lo, _, step = (float(v) for v in depth_bins)
    k = torch.arange(num_depth_bins(depth_bins), device=device, dtype=torch.float64)
    return (lo + step * k).to(dtype)


def _geometry_dtype(*tensors: Tensor | None) -> torch.dtype:
    return torch.float64 if any(t is not None and t.dtype == torch.float64 for t in tensors) else torch.float32


#: Where a frustum's rays go through the image: the feature-cell centres, or LSS's linspace pixels.
FRUSTUM_PIXELS = FRUSTUM_CHOICES


def frustum_pixels(factor: int, h: int, w: int, frustum: str = "centres", device=None,
                   dtype=torch.float32) -> tuple[Tensor, Tensor]:
    """Pixel coordinates (u (w,), v (h,)) of the rays of a (h, w) feature map at ``factor``.

    ``centres``: ``(c + 0.5) * d`` and ``(r + 0.5) * d`` (spec §6); ``lss``: ``linspace(0, fW - 1, w)``
    and ``linspace(0, fH - 1, h)`` with ``fW = w * d``, ``fH = h * d``, as LSS's ``create_frustum``.
    """
    if frustum == "lss":
        return (torch.linspace(0, w * factor - 1, w, device=device, dtype=dtype),
                torch.linspace(0, h * factor - 1, h, device=device, dtype=dtype))
    if frustum != "centres":
        raise ValueError(f"frustum: expected one of {', '.join(FRUSTUM_PIXELS)}, got '{frustum}'")
    cols = torch.arange(w, device=device, dtype=dtype)
    rows = torch.arange(h, device=device, dtype=dtype)
    return (cols + 0.5) * factor, (rows + 0.5) * factor


def _cell_rays(inv_intrinsics: Tensor, factor: int, h: int, w: int, frustum: str = "centres") -> Tensor:
    """Rays through the feature cells' pixels (:func:`frustum_pixels`) at unit camera depth: (B, N, h*w, 3)."""
    u, v = frustum_pixels(factor, h, w, frustum, inv_intrinsics.device, inv_intrinsics.dtype)  # (w,), (h,)
    vv, uu = torch.meshgrid(v, u, indexing="ij")  # (h, w) each
    pix = torch.stack([uu, vv, torch.ones_like(uu)], -1)  # (h, w, 3)
    return pix.reshape(h * w, 3) @ inv_intrinsics.transpose(-1, -2)  # (B, N, h*w, 3)


def _grid_transform(grid_from_cam: Tensor, bev_aug: Tensor | None) -> Tensor:
    """(B, N, 4, 4): grid_from_cam, with the per-sample augmentation applied after it."""
    if bev_aug is None:
        return grid_from_cam
    if bev_aug.shape != (grid_from_cam.shape[0], 4, 4):
        raise ValueError(f"bev_aug: expected shape ({grid_from_cam.shape[0]}, 4, 4), got {tuple(bev_aug.shape)}")
    return bev_aug.to(grid_from_cam.dtype)[:, None] @ grid_from_cam  # (B, N, 4, 4)


#: How a point's coordinate becomes a cell index: ``floor`` (spec §6) or ``trunc`` (LSS's
#: ``voxel_pooling``: ``((p - (bx - dx/2)) / dx).long()``, rounding toward zero, so a point up to
#: one cell below a lower bound lands in the first cell; with LSS's single z cell of 20 m that keeps
#: z in (zmin - 20, zmax)).
BINNINGS = ("floor", "trunc")


def _bin_points(points: Tensor, valid: Tensor, xbound, ybound, zbound,
                binning: str = "floor") -> tuple[Tensor, Tensor, Tensor, int, int]:
    """Points (B, ..., 3) in the grid frame, a (B, ...) mask of candidates -> kept flat point
    indices (P,), their flat BEV cells (P,), the kept points (P, 3), H, W."""
    xmin, _, dx = (float(v) for v in xbound[:3])
    ymin, _, dy = (float(v) for v in ybound[:3])
    zmin, zmax = (float(v) for v in zbound[:2])
    H, W = grid_size(xbound), grid_size(ybound)
    index = torch.floor if binning == "floor" else torch.trunc
    fi = index((points[..., 0] - xmin) / dx)  # (B, ...) float: NaN and huge values compare False
    fj = index((points[..., 1] - ymin) / dy)
    z = points[..., 2]
    if binning == "floor":
        in_z = (z >= zmin) & (z < zmax)
    else:  # one z cell of zmax - zmin, index trunc((z - zmin) / dz) == 0
        fz = torch.trunc((z - zmin) / (zmax - zmin))
        in_z = fz == 0
    keep = valid & (fi >= 0) & (fi < H) & (fj >= 0) & (fj < W) & in_z  # (B, ...)
    flat = torch.nonzero(keep.reshape(-1)).squeeze(1)  # (P,)
    per_sample = keep[0].numel()
    b = flat // per_sample  # (P,)
    i = fi.reshape(-1)[flat].long()
    j = fj.reshape(-1)[flat].long()
    bev = b * (H * W) + i * W + j  # (P,)
    return flat, bev, points.reshape(-1, 3)[flat], H, W


def _check_geometry(inv_intrinsics: Tensor, grid_from_cam: Tensor, B: int, N: int) -> None:
    if inv_intrinsics.shape != (B, N, 3, 3):
        raise ValueError(f"inv_intrinsics: expected shape ({B}, {N}, 3, 3), got {tuple(inv_intrinsics.shape)}")
    if grid_from_cam.shape != (B, N, 4, 4):
        raise ValueError(f"grid_from_cam: expected shape ({B}, {N}, 4, 4), got {tuple(grid_from_cam.shape)}")


def lidar_lift_indices(
    depth: Tensor,
    inv_intrinsics: Tensor,
    grid_from_cam: Tensor,
    factor: int,
    xbound: Sequence[float],
    ybound: Sequence[float],
    zbound: Sequence[float] = DEFAULT_ZBOUND,
    bev_aug: Tensor | None = None,
) -> LiftIndex:
    """The LiDAR-aided lift (spec §6): one point per feature cell with pooled depth > 0.

    depth (B, N, h, w) pooled depth at factor d (0 = no LiDAR point), inv_intrinsics (B, N, 3, 3)
    = inv(K'), grid_from_cam (B, N, 4, 4), bev_aug (B, 4, 4) or None; xbound/ybound are
    (min, max, step), zbound (min, max). feature_index points into the (B*N*h*w) cells.
    """
    B, N, h, w = depth.shape
    _check_geometry(inv_intrinsics, grid_from_cam, B, N)
    dtype = _geometry_dtype(depth, inv_intrinsics, grid_from_cam, bev_aug)
    with torch.autocast(depth.device.type, enabled=False):
        delta = depth.to(dtype).reshape(B, N, h * w)  # (B, N, h*w)
        rays = _cell_rays(inv_intrinsics.to(dtype), factor, h, w)  # (B, N, h*w, 3)
        p_cam = delta[..., None] * rays  # (B, N, h*w, 3)
        m = _grid_transform(grid_from_cam.to(dtype), bev_aug)  # (B, N, 4, 4)
        p_grid = p_cam @ m[..., :3, :3].transpose(-1, -2) + m[..., None, :3, 3]  # (B, N, h*w, 3)
        flat, bev, points, H, W = _bin_points(p_grid, delta > 0, xbound, ybound, zbound)
    return LiftIndex(flat, bev, points, B, H, W)


def frustum_lift_indices(
    inv_intrinsics: Tensor,
    grid_from_cam: Tensor,
    factor: int,
    feature_hw: tuple[int, int],
    xbound: Sequence[float],
    ybound: Sequence[float],
    zbound: Sequence[float] = DEFAULT_ZBOUND,
    depth_bins: Sequence[float] = DEFAULT_DEPTH_BINS,
    bev_aug: Tensor | None = None,
    frustum: str = "centres",
    binning: str = "floor",
) -> LiftIndex:
    """The LSS lift: for every feature cell (h, w) and depth bin, the point at the bin's depth on
    the cell's ray, same frames and binning as :func:`lidar_lift_indices`. ``frustum``: the rays
    through the cell centres or through LSS's pixels (:func:`frustum_pixels`); ``binning``: spec
    §6's ``floor`` or LSS's own ``trunc`` (:data:`BINNINGS`, a model with LSS's frames).

    feature_index points into the flattened (B*N*D*h*w) frustum (depth bins before rows).
    """
    B, N = inv_intrinsics.shape[:2]
    h, w = feature_hw
    _check_geometry(inv_intrinsics, grid_from_cam, B, N)
    dtype = _geometry_dtype(inv_intrinsics, grid_from_cam, bev_aug)
    with torch.autocast(inv_intrinsics.device.type, enabled=False):
        depths = depth_bin_values(depth_bins, inv_intrinsics.device, dtype)  # (D,)
        rays = _cell_rays(inv_intrinsics.to(dtype), factor, h, w, frustum)  # (B, N, h*w, 3)
        p_cam = depths[:, None, None] * rays[:, :, None]  # (B, N, D, h*w, 3)
        m = _grid_transform(grid_from_cam.to(dtype), bev_aug)[:, :, None]  # (B, N, 1, 4, 4)
        p_grid = p_cam @ m[..., :3, :3].transpose(-1, -2) + m[..., None, :3, 3]  # (B, N, D, h*w, 3)
        valid = torch.ones(p_grid.shape[:-1], dtype=torch.bool, device=p_grid.device)  # (B, N, D, h*w)
        flat, bev, points, H, W = _bin_points(p_grid, valid, xbound, ybound, zbound, binning)
    return LiftIndex(flat, bev, points, B, H, W)
