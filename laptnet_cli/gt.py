"""Ground-truth BEV grids: one exact rasteriser for box footprints and map polygons (spec §2, §3).

The rule (spec §2): cell ``(i, j)`` is set iff its centre ``(xmin + (i+0.5)dx, ymin + (j+0.5)dy)``
is covered by the polygon (shapely ``covers``: boundary included, hole interior excluded, a hole's
edge included). :func:`rasterise` implements it as a vectorised even-odd scanline over the grid
rows (one row per cell-centre x), which is exact for every cell whose centre is farther than a
rigorous floating-point error bound from the polygon's boundary; the few cells within that bound
(centres lying on an edge, rows through a vertex or along a vertical edge) are decided by GEOS
itself (``shapely.intersects_xy``, which for a point equals ``covers``). The result therefore
equals the brute-force ``covers`` test on every cell, at the cost of O(edges + crossings + cells
filled) per call, with no Python loop over polygons, rows or cells.
"""

from __future__ import annotations

import numpy as np
import shapely

from laptnet_cli.conventions import GridConfig

_EPS = np.finfo(np.float64).eps
_POLYGON = 3
_MULTI_TYPES = (4, 5, 6, 7)  # MultiPoint, MultiLineString, MultiPolygon, GeometryCollection


def cell_centres(grid: GridConfig) -> tuple[np.ndarray, np.ndarray]:
    """Cell-centre coordinates ``(xs (H,), ys (W,))`` in the grid frame, float64 (spec §2)."""
    x0, _, dx = grid.xbound
    y0, _, dy = grid.ybound
    return x0 + (np.arange(grid.H) + 0.5) * dx, y0 + (np.arange(grid.W) + 0.5) * dy


def _ranges(lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Expand integer ranges ``[lo, hi)`` into ``(which range, value)`` pairs, vectorised."""
    n = np.maximum(hi - lo, 0)
    total = int(n.sum())
    which = np.repeat(np.arange(len(n)), n)
    if total == 0:
        return which, np.zeros(0, dtype=np.int64)
    offset = np.arange(total) - np.repeat(np.cumsum(n) - n, n)
    return which, lo[which] + offset


def polygon_parts(geoms) -> np.ndarray:
    """The non-empty Polygon parts of geometries (multi-parts and collections flattened).

    Invalid inputs are repaired with ``shapely.make_valid`` first, so that even-odd filling equals
    ``covers``; collapsed (zero-area) pieces such as lines and points cover no cell centre here.
    """
    parts = np.asarray(geoms, dtype=object).reshape(-1)
    if parts.size == 0:
        return parts
    invalid = ~shapely.is_valid(parts)
    if invalid.any():
        parts = parts.copy()
        parts[invalid] = shapely.make_valid(parts[invalid])
    while True:
        types = shapely.get_type_id(parts)
        multi = np.isin(types, _MULTI_TYPES)
        if not multi.any():
            break
        parts = np.concatenate([parts[~multi], shapely.get_parts(parts[multi])])
    parts = parts[(shapely.get_type_id(parts) == _POLYGON)]
    return parts[~shapely.is_empty(parts)]


def rasterise(geoms, grid: GridConfig) -> np.ndarray:
    """Bool (H, W) grid of the cells whose centre is covered by any of ``geoms`` (grid frame).

    ``geoms``: shapely geometries (Polygon, MultiPolygon, ...) in grid-frame metres, float64.
    """
    H, W = grid.H, grid.W
    out = np.zeros((H, W), dtype=bool)
    parts = polygon_parts(geoms)
    if parts.size == 0:
        return out
    xs, ys = cell_centres(grid)
    x0, y0, dy = grid.xbound[0], grid.ybound[0], grid.ybound[2]

    # A part whose bounding box holds no cell centre cannot cover one (exact comparisons).
    bounds = shapely.bounds(parts)
    near = (bounds[:, 2] >= xs[0]) & (bounds[:, 0] <= xs[-1]) & (bounds[:, 3] >= ys[0]) & (bounds[:, 1] <= ys[-1])
    parts, bounds = parts[near], bounds[near]
    if parts.size == 0:
        return out

    rings, ring_part = shapely.get_rings(parts, return_index=True)
    coords, coord_ring = shapely.get_coordinates(rings, return_index=True)
    same = coord_ring[1:] == coord_ring[:-1]  # consecutive vertices of one (closed) ring = an edge
    p1, p2 = coords[:-1][same], coords[1:][same]
    edge_part = ring_part[coord_ring[:-1][same]]

    # Error bound (metres) of a computed crossing y and of the centre/index arithmetic. A crossing
    # y1 + (x - x1) * ((y2 - y1) / (x2 - x1)) has |x - x1| <= |x2 - x1|, so its absolute error is
    # below ~8 eps * S whatever the slope; 64 eps * S leaves a wide margin.
    scale = 1.0 + max(float(np.abs(coords).max()), *(abs(v) for v in grid.xbound + grid.ybound))
    tol = 64.0 * _EPS * scale
    band = tol / dy  # the same bound in index units of j

    # Rows where a vertex sits (or a vertical edge runs) on the centre line: decided exactly.
    vlo = np.searchsorted(xs, p1[:, 0] - tol, "left")
    vhi = np.searchsorted(xs, p1[:, 0] + tol, "right")
    which, vrows = _ranges(vlo, vhi)
    vkeys = np.unique(edge_part[which] * H + vrows)

    # Crossings of every edge with the centre lines x = xs[i], half-open in x (even-odd rule).
    ex_lo = np.minimum(p1[:, 0], p2[:, 0])
    ex_hi = np.maximum(p1[:, 0], p2[:, 0])
    edge, rows = _ranges(np.searchsorted(xs, ex_lo, "left"), np.searchsorted(xs, ex_hi, "left"))
    a, b = p1[edge], p2[edge]
    ycross = a[:, 1] + (xs[rows] - a[:, 0]) * ((b[:, 1] - a[:, 1]) / (b[:, 0] - a[:, 0]))
    u = (ycross - y0) / dy - 0.5  # crossing position in units of j (cell centres at integers)
    keys = edge_part[edge] * H + rows
    if vkeys.size:
        keep = ~np.isin(keys, vkeys)
        keys, u = keys[keep], u[keep]
    order = np.lexsort((u, keys))
    keys, u = keys[order], u[order]
    # Each (part, row) group holds an even number of crossings; guard anyway (then decide exactly).
    if keys.size:
        gkeys, gstart, gcount = np.unique(keys, return_index=True, return_counts=True)
        odd = gcount % 2 == 1
        if odd.any():
            bad = gkeys[odd]
            vkeys = np.union1d(vkeys, bad)
            keep = ~np.isin(keys, bad)
            keys, u = keys[keep], u[keep]

    # Fill the cells strictly inside each (sorted, paired) crossing interval, away from the band.
    ua, ub, prow = u[0::2], u[1::2], keys[0::2] % H
    js = np.maximum(np.floor(ua + band) + 1, 0).astype(np.int64)
    je = np.minimum(np.ceil(ub - band) - 1, W - 1).astype(np.int64)
    ok = js <= je
    stride = W + 1
    size = H * stride
    diff = np.bincount(prow[ok] * stride + js[ok], minlength=size)[:size]
    diff -= np.bincount(prow[ok] * stride + je[ok] + 1, minlength=size)[:size]
    out |= (np.cumsum(diff).reshape(H, stride)[:, :W] > 0)

    # Uncertain cells: centres within the band of a crossing, and whole vertex rows of a part.
    clo = np.maximum(np.ceil(u - band), 0).astype(np.int64)
    chi = np.minimum(np.floor(u + band), W - 1).astype(np.int64) + 1
    which, cj = _ranges(clo, chi)
    ukeys, uj = [keys[which]], [cj]
    if vkeys.size:
        vpart = vkeys // H
        blo = np.maximum(np.ceil((bounds[vpart, 1] - y0) / dy - 0.5 - band), 0).astype(np.int64)
        bhi = np.minimum(np.floor((bounds[vpart, 3] - y0) / dy - 0.5 + band), W - 1).astype(np.int64) + 1
        which, vj = _ranges(blo, bhi)
        ukeys.append(vkeys[which])
        uj.append(vj)
    ukeys, uj = np.concatenate(ukeys), np.concatenate(uj)
    if ukeys.size:
        cells = np.unique(ukeys.astype(np.int64) * W + uj)  # (part * H + row) * W + j
        part, rest = np.divmod(cells, H * W)
        row, col = np.divmod(rest, W)
        hit = shapely.intersects_xy(parts[part], xs[row], ys[col])
        out[row[hit], col[hit]] = True
    return out


# --- per-sample ground truth ----------------------------------------------------------------

#: Bottom corners of a box in its own frame, in units of (length, width): x along the heading.
_BOTTOM_CORNERS = np.array([[0.5, 0.5], [-0.5, 0.5], [-0.5, -0.5], [0.5, -0.5]])


def box_footprints(translation, size, rotation, grid_from_global) -> np.ndarray:
    """(N, 4, 2) grid-frame x-y of the bottom corners of 3D boxes given in the global frame.

    ``size`` is nuScenes' ``[width, length, height]`` (length along the box's x, its heading);
    ``rotation`` (N, 4) wxyz. Float64 throughout (global coordinates are thousands of metres).
    """
    from laptnet_cli.geometry import quaternion_to_rotation

    translation = np.asarray(translation, dtype=np.float64).reshape(-1, 3)
    size = np.asarray(size, dtype=np.float64).reshape(-1, 3)
    n = len(translation)
    if n == 0:
        return np.zeros((0, 4, 2))
    local = np.empty((n, 4, 3))
    local[:, :, 0] = _BOTTOM_CORNERS[None, :, 0] * size[:, None, 1]
    local[:, :, 1] = _BOTTOM_CORNERS[None, :, 1] * size[:, None, 0]
    local[:, :, 2] = -0.5 * size[:, None, 2]
    rot = quaternion_to_rotation(np.asarray(rotation, dtype=np.float64).reshape(-1, 4))
    corners_global = np.einsum("nij,nkj->nki", rot, local) + translation[:, None, :]
    mat = np.asarray(grid_from_global, dtype=np.float64)
    return (corners_global @ mat[:2, :3].T + mat[:2, 3])
