"""The PointPillars pillar encoder (Lang et al., 2019) on the GT grid: LiDAR points -> a BEV pseudo-image.

One pillar per grid cell (spec §6's cell rule: ``i = floor((x - xmin) / dx)``, ``j = floor((y - ymin)
/ dy)``, kept when ``0 <= i < H``, ``0 <= j < W`` and ``zmin <= z < zmax``), so the pseudo-image lies on
the grid the camera features are pooled into and the decoder predicts. Each point (x, y, z,
intensity, grid frame; with ``point_features="xyzit"`` also its sweep's time lag, mmdet3d's and
BEVFusion's fifth feature) is decorated with its offsets from the mean of its pillar's points (3)
and from the pillar centre (2): 9 features (xyzi) or 10 (xyzit). A PFN layer (Linear without bias, BatchNorm1d over the
points, ReLU) maps them to C channels; a pillar's feature is the max over its points; empty pillars
are 0. Everything is vectorised over the points of a whole batch: the per-pillar mean is a
``scatter_add``, the per-pillar max a ``scatter_reduce``, no padding of pillars to a fixed point
count and no Python loop over samples or pillars.

``max_points`` caps the points of a pillar (the paper's N = 32 per pillar): a pillar keeps its
first ``max_points`` points in the order they are given (the sweep's own order), so the choice is
deterministic and the same on every device.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from laptnet_cli.conventions import POINT_FEATURE_COLUMNS

#: Point features the encoder reads, per ``point_features``: x, y, z (grid frame, metres), intensity
#: (xyzi: 4) and the sweep's time lag in seconds (xyzit: 5).
POINT_FEATURES = {name: len(columns) for name, columns in POINT_FEATURE_COLUMNS.items()}
#: Offsets each point is decorated with: from the pillar's point mean (3) and from its centre (2).
DECORATION = 5


def decorated_features(point_features: str) -> int:
    """Features per decorated point: the point's own (4 or 5) and the 5 offsets: 9 (xyzi) or 10 (xyzit)."""
    return POINT_FEATURES[point_features] + DECORATION


def pillar_index(points: Tensor, batch: Tensor, xbound, ybound, zbound) -> tuple[Tensor, Tensor, Tensor]:
    """Grid cell of every point. points (P, >=3) grid frame, batch (P,) int64 sample of each point
    -> (keep (P,) bool, i (P,) int64, j (P,) int64). The cell is computed in float64, so a point on
    a cell edge falls in the cell above it exactly as spec §6 says (``x = xmin + i dx`` is in cell i)."""
    xmin, xmax, dx = (float(v) for v in xbound)
    ymin, ymax, dy = (float(v) for v in ybound)
    h, w = round((xmax - xmin) / dx), round((ymax - ymin) / dy)
    p = points[:, :3].double()  # (P, 3)
    i = torch.floor((p[:, 0] - xmin) / dx)
    j = torch.floor((p[:, 1] - ymin) / dy)
    keep = (i >= 0) & (i < h) & (j >= 0) & (j < w) & (p[:, 2] >= float(zbound[0])) & (p[:, 2] < float(zbound[1]))
    keep = keep & (batch >= 0)
    return keep, i.long(), j.long()


def capped_order(cell: Tensor, max_points: int) -> Tensor:
    """Indices of the points kept when each cell keeps its first ``max_points`` points (in the given
    order): cell (P,) int64 -> kept indices (P',) int64 in ascending order."""
    position = torch.arange(cell.shape[0], device=cell.device)  # (P,)
    # (P,) points grouped by cell, each group in input order: a stable sort, as a sort of unique keys
    # (cell, position), which ONNX's TopK can do (laptnet export)
    order = torch.sort(cell * cell.shape[0] + position).indices
    sorted_cell = cell[order]
    first = torch.ones_like(sorted_cell, dtype=torch.bool)
    first[1:] = sorted_cell[1:] != sorted_cell[:-1]
    starts = torch.nonzero(first).squeeze(1)  # (U,) start of each group in the sorted list
    group = torch.cumsum(first.long(), 0) - 1  # (P,) group of each sorted point
    rank = position - starts[group]  # (P,) position within its cell
    return torch.sort(order[rank < max_points]).values


class PillarEncoder(nn.Module):
    """LiDAR points of a batch -> the (B, C, H, W) pillar pseudo-image on the grid.

    forward(points (P, F) float: x, y, z, intensity in the grid frame, with ``point_features="xyzit"``
    (F = 5) also the time lag; batch (P,) int64 in [0, B); batch_size B) -> (B, C, H, W). Points outside
    the grid or zbound are ignored.
    """

    def __init__(self, channels: int, xbound, ybound, zbound, *, max_points: int, point_features: str):
        super().__init__()
        if channels < 1 or max_points < 1:
            raise ValueError(f"channels and max_points must be >= 1, got {channels}, {max_points}")
        if point_features not in POINT_FEATURES:
            raise ValueError(f"point_features: expected one of {', '.join(POINT_FEATURES)}, got '{point_features}'")
        self.point_features, self.width = point_features, POINT_FEATURES[point_features]  # F: 4 or 5
        self.xbound, self.ybound, self.zbound = tuple(xbound), tuple(ybound), tuple(zbound)
        self.H = round((self.xbound[1] - self.xbound[0]) / self.xbound[2])
        self.W = round((self.ybound[1] - self.ybound[0]) / self.ybound[2])
        self.channels, self.max_points = int(channels), int(max_points)
        self.linear = nn.Linear(decorated_features(point_features), channels, bias=False)  # (F + 5) -> C
        self.norm = nn.BatchNorm1d(channels, eps=1e-3, momentum=0.01)  # the PointPillars PFN's BatchNorm

    def decorate(self, points: Tensor, batch: Tensor) -> tuple[Tensor, Tensor]:
        """The kept points' F + 5 features and their pillar: -> (features (P', F + 5), pillar (P',) int64 in
        [0, B * H * W), row-major (b, i, j))."""
        if points.shape[1] != self.width:
            columns = ", ".join(POINT_FEATURE_COLUMNS[self.point_features])
            raise ValueError(f"points: expected (P, {self.width}) ({columns}), got {tuple(points.shape)}")
        keep, i, j = pillar_index(points, batch, self.xbound, self.ybound, self.zbound)
        pillar = (batch * self.H + i) * self.W + j  # (P,) int64; meaningless where not kept
        kept = torch.nonzero(keep).squeeze(1)
        kept = kept[capped_order(pillar[kept], self.max_points)]  # (P',) the first max_points of each pillar
        pts, pillar, i, j = points[kept].to(self.linear.weight.dtype), pillar[kept], i[kept], j[kept]
        cells, inverse = torch.unique(pillar, return_inverse=True)  # (U,), (P',)
        count = pts.new_zeros(cells.shape[0]).index_add_(0, inverse, torch.ones_like(pts[:, 0]))
        total = pts.new_zeros((cells.shape[0], 3)).index_add_(0, inverse, pts[:, :3])  # (U, 3)
        mean = total / count[:, None]  # (U, 3) the pillar's point mean
        centre_x = self.xbound[0] + (i.to(pts.dtype) + 0.5) * self.xbound[2]  # (P',) the pillar centre
        centre_y = self.ybound[0] + (j.to(pts.dtype) + 0.5) * self.ybound[2]
        features = torch.cat([
            pts,  # (P', F) x, y, z, intensity (and the time lag)
            pts[:, :3] - mean[inverse],  # offsets from the pillar's mean
            (pts[:, 0] - centre_x)[:, None], (pts[:, 1] - centre_y)[:, None],  # offsets from its centre
        ], dim=1)  # (P', F + 5)
        return features, pillar

    def forward(self, points: Tensor, batch: Tensor, batch_size: int) -> Tensor:
        features, pillar = self.decorate(points, batch)  # (P', F + 5), (P',)
        y = self.linear(features)  # (P', C)
        if self.training and len(y) < 2:  # batch statistics need two values: normalise with the running ones
            n = self.norm
            y = nn.functional.batch_norm(y, n.running_mean, n.running_var, n.weight, n.bias, False, 0.0, n.eps)
        elif torch.compiler.is_exporting():  # the same normalisation; torch.export cannot guard nn.BatchNorm1d's
            n = self.norm  # check for an empty input when the point count is data-dependent (laptnet export)
            y = torch.ops.aten._native_batch_norm_legit_no_training(y, n.weight, n.bias, n.running_mean,
                                                                      n.running_var, 0.0, n.eps)[0]
        else:
            y = self.norm(y)
        x = torch.relu(y)  # (P', C)
        canvas = x.new_zeros((batch_size * self.H * self.W, self.channels))  # (B*H*W, C), empty pillars 0
        index = pillar[:, None].expand(-1, self.channels)  # (P', C)
        canvas = canvas.scatter_reduce(0, index, x, "amax", include_self=True)  # ReLU >= 0: max with 0 changes nothing
        return canvas.view(batch_size, self.H, self.W, self.channels).permute(0, 3, 1, 2)  # (B, C, H, W)
