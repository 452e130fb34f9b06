"""The line rule of ground-truth grids (spec §3): a cell of a line class is set iff the distance
from its centre to a line of the class is <= w/2 (``gen-gt --line-width w``).

Vectorised over all segments of all lines of a batch: per segment, the cell rows whose centre can
be within w/2 of it, per such row the range of columns that can (the part of the segment within
w/2 of the row, widened by w/2), then the exact point-to-segment distance of every candidate cell
(numpy, float64). Where that distance is within a wide margin of its floating-point error of w/2,
GEOS decides (``shapely.distance``, the reference), so that the grids equal the brute-force
per-cell distance test. A distance to a polyline is the least distance to its segments, so each
segment is tested on its own.
"""

from __future__ import annotations

import numpy as np
import shapely

from laptnet_cli.conventions import GridConfig
from laptnet_cli.gt.raster import flat_ranges

#: Candidates tested in one chunk (bounds the memory of a batch with many long lines).
_CHUNK = 1 << 20
#: Relative width of the band of d^2 around (w/2)^2 decided by GEOS: far above numpy's rounding
#: error (about 1e-15 of the squared coordinate scale), far below any real distance difference.
_TIE = 1e-9


def line_cells(vertices, line, layer, n_layers: int, grid: GridConfig, width: float) -> np.ndarray:
    """Bool (n_layers, H * W): the cells within ``width / 2`` of the lines of each layer.

    ``vertices`` (V, 2) grid-frame metres, float64; ``line`` (V,) the line of each vertex (a
    segment joins consecutive vertices of one line; consecutive lines have different labels);
    ``layer`` (V,) the output layer of each vertex's line.
    """
    H, W = grid.H, grid.W
    out = np.zeros((n_layers, H * W), dtype=bool)
    vertices = np.asarray(vertices, dtype=np.float64).reshape(-1, 2)
    line = np.asarray(line).reshape(-1)
    layer = np.asarray(layer, dtype=np.int64).reshape(-1)
    if len(vertices) == 0:
        return out
    r = 0.5 * float(width)
    joined = np.flatnonzero(line[1:] == line[:-1])  # segment k: vertices k and k + 1
    single = np.ones(len(vertices), dtype=bool)  # a line of one vertex (a clipped point) is its point
    single[joined] = single[joined + 1] = False
    p = np.concatenate([vertices[joined], vertices[single]])
    q = np.concatenate([vertices[joined + 1], vertices[single]])
    seg_layer = np.concatenate([layer[joined], layer[single]])
    xs, ys = grid.cell_centres()

    # Rows whose centre x is within r of the segment's x extent.
    x_lo, x_hi = np.minimum(p[:, 0], q[:, 0]), np.maximum(p[:, 0], q[:, 0])
    scale = np.maximum(np.abs(np.concatenate([p, q], axis=1)).max(axis=1), max(abs(xs[0]), abs(xs[-1]),
                                                                                 abs(ys[0]), abs(ys[-1])))
    slack = 1e-9 * (scale + r)  # widens candidate ranges only (never decides a cell)
    i0 = np.searchsorted(xs, x_lo - r - slack, "left")
    i1 = np.searchsorted(xs, x_hi + r + slack, "right")
    seg, row = np.repeat(np.arange(len(p)), np.maximum(i1 - i0, 0)), flat_ranges(i0, i1)
    if not len(seg):
        return out
    # Per (segment, row): the part of the segment with x within r of the row, its y extent, +- r.
    px, py, vx, vy = p[seg, 0], p[seg, 1], q[seg, 0] - p[seg, 0], q[seg, 1] - p[seg, 1]
    xi = xs[row]
    flat = vx == 0
    with np.errstate(divide="ignore", invalid="ignore"):
        ta, tb = (xi - r - px) / vx, (xi + r - px) / vx
    t_lo = np.where(flat, 0.0, np.clip(np.minimum(ta, tb), 0.0, 1.0))
    t_hi = np.where(flat, 1.0, np.clip(np.maximum(ta, tb), 0.0, 1.0))
    ya, yb = py + t_lo * vy, py + t_hi * vy
    s = slack[seg] + 1e-9 * np.abs(vy)
    j0 = np.searchsorted(ys, np.minimum(ya, yb) - r - s, "left")
    j1 = np.searchsorted(ys, np.maximum(ya, yb) + r + s, "right")
    counts = np.maximum(j1 - j0, 0)
    ends = np.cumsum(counts)
    starts = np.concatenate([[0], np.flatnonzero(np.diff(ends // _CHUNK)) + 1, [len(counts)]])
    r2 = r * r
    for a, b in zip(starts[:-1], starts[1:], strict=True):
        k = np.repeat(np.arange(a, b), counts[a:b])  # (seg, row) pair of each candidate
        col = flat_ranges(j0[a:b], j1[a:b])
        sk = seg[k]
        # distance^2 from the centre (xs[row], ys[col]) to segment sk
        wx, wy = xi[k] - px[k], ys[col] - py[k]
        ux, uy = vx[k], vy[k]
        length2 = ux * ux + uy * uy
        with np.errstate(divide="ignore", invalid="ignore"):
            t = np.where(length2 > 0, np.clip((wx * ux + wy * uy) / length2, 0.0, 1.0), 0.0)
        ex, ey = wx - t * ux, wy - t * uy
        d2 = ex * ex + ey * ey
        tie = _TIE * (scale[sk] + r) ** 2
        hit = d2 < r2 - tie
        near = np.flatnonzero(np.abs(d2 - r2) <= tie)
        if near.size:  # GEOS's distance, the reference, decides these few
            a_pts, b_pts = p[sk[near]], q[sk[near]]
            segs = shapely.linestrings(np.stack([a_pts, b_pts], axis=1))
            point = np.equal(a_pts, b_pts).all(axis=1)
            if point.any():
                segs[point] = shapely.points(a_pts[point])
            hit[near] = shapely.distance(segs, shapely.points(xs[row[k[near]]], ys[col[near]])) <= r
        out[seg_layer[sk[hit]], row[k[hit]] * W + col[hit]] = True
    return out
