"""The cell-centre rule of ground-truth grids: one exact rasteriser for box footprints and map polygons (spec §2, §3).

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

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import shapely

from laptnet_cli.conventions import GridConfig
from laptnet_cli.gt.format import packed_bytes, unpack_grids

_EPS = np.finfo(np.float64).eps
_POLYGON = 3
_MULTI_TYPES = (4, 5, 6, 7)  # MultiPoint, MultiLineString, MultiPolygon, GeometryCollection


def flat_ranges(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """The integers of every range ``[lo, hi)`` (empty where ``hi <= lo``), concatenated, in three
    passes (a repeat of each range's offset, an arange, their sum)."""
    n = np.maximum(hi - lo, 0)
    return np.repeat(lo - (np.cumsum(n) - n), n) + np.arange(int(n.sum()))


def _ranges(lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Expand integer ranges ``[lo, hi)`` into ``(which range, value)`` pairs, vectorised."""
    return np.repeat(np.arange(len(lo)), np.maximum(hi - lo, 0)), flat_ranges(lo, hi)


def polygon_parts(geoms, labels=None) -> tuple[np.ndarray, np.ndarray]:
    """The non-empty Polygon parts of geometries (multi-parts and collections flattened), each
    with the label of the geometry it came from (default: its index).

    Invalid inputs are repaired with ``shapely.make_valid`` first, so that even-odd filling equals
    ``covers``; collapsed (zero-area) pieces such as lines and points cover no cell centre here.
    (Map polygons, validated and split once when the map was loaded, do not come here: see
    :func:`rasterise_layers`' ``valid``.)
    """
    parts = np.asarray(geoms, dtype=object).reshape(-1)
    labels = np.arange(len(parts)) if labels is None else np.asarray(labels, dtype=np.int64).reshape(-1)
    if parts.size == 0:
        return parts, labels
    invalid = ~shapely.is_valid(parts)
    if invalid.any():
        parts = parts.copy()
        parts[invalid] = shapely.make_valid(parts[invalid])
    while True:
        multi = np.isin(shapely.get_type_id(parts), _MULTI_TYPES)
        if not multi.any():
            break
        inner, index = shapely.get_parts(parts[multi], return_index=True)
        parts = np.concatenate([parts[~multi], inner])
        labels = np.concatenate([labels[~multi], labels[multi][index]])
    keep = (shapely.get_type_id(parts) == _POLYGON) & ~shapely.is_empty(parts)
    return parts[keep], labels[keep]


def rasterise(geoms, grid: GridConfig) -> np.ndarray:
    """Bool (H, W) grid of the cells whose centre is covered by any of ``geoms`` (grid frame).

    ``geoms``: shapely geometries (Polygon, MultiPolygon, ...) in grid-frame metres, float64.
    """
    return rasterise_layers([geoms], grid)[0]


def convex_quads(corners) -> np.ndarray:
    """Bool (N,): which (N, 4, 2) quadrilaterals are provably strictly convex (hence valid polygons).

    All four turns ``(c[k+1] - c[k]) x (c[k+2] - c[k+1])`` must share a sign with a magnitude above
    a bound of their floating-point error (the differences err by <= eps * S each, S the largest
    |coordinate|; the products by a few eps more), so the exact turns share it too.
    """
    c = np.asarray(corners, dtype=np.float64)
    if len(c) == 0:
        return np.zeros(0, dtype=bool)
    cx, cy = c[:, :, 0], c[:, :, 1]  # (N, 4) each: per component, no short axes to reduce over
    nxt = [1, 2, 3, 0]
    dx, dy = cx[:, nxt] - cx, cy[:, nxt] - cy  # edge vectors
    ex, ey = dx[:, nxt], dy[:, nxt]  # the next edge
    a, b = dx * ey, dy * ex
    turn = a - b
    scale = np.maximum(_max4(np.abs(cx)), _max4(np.abs(cy)))[:, None]
    bound = 16 * _EPS * (scale * ((np.abs(dx) + np.abs(dy)) + (np.abs(ex) + np.abs(ey))) + np.abs(a) + np.abs(b))
    positive, negative = turn > bound, turn < -bound
    return (positive[:, 0] & positive[:, 1] & positive[:, 2] & positive[:, 3]) | \
        (negative[:, 0] & negative[:, 1] & negative[:, 2] & negative[:, 3])


@dataclass(frozen=True)
class RingParts:
    """Polygon parts given as closed rings of vertices (grid frame, float64): the rasteriser's own
    input form, for callers that hold polygon coordinates already (the map's, see
    :func:`laptnet_cli.gt.targets.map_ring_parts`) and need no shapely geometry per sample.

    ``vertices`` (V, 2); ``ring`` (V,) a label per vertex (an edge joins consecutive vertices of one
    label; each ring repeats its first vertex last, as shapely's coordinates do; consecutive rings
    have different labels); ``part`` (V,) the part of each vertex, 0 .. P-1; ``bounds`` (P, 4)
    xmin, ymin, xmax, ymax of each part's vertices; ``layer`` (P,) its output layer; ``shapes(ids)``
    the shapely Polygons of parts ``ids`` (the same coordinates), only for the few cells decided
    exactly. Each part must be a valid Polygon (holes inside its shell, no self-crossing).
    """

    vertices: np.ndarray
    ring: np.ndarray
    part: np.ndarray
    bounds: np.ndarray
    layer: np.ndarray
    shapes: Callable


def _shapely_ring_parts(parts: np.ndarray, bounds: np.ndarray, layer: np.ndarray) -> RingParts:
    """Valid shapely Polygons as :class:`RingParts`."""
    rings, ring_part = shapely.get_rings(parts, return_index=True)
    coords, coord_ring = shapely.get_coordinates(rings, return_index=True)
    return RingParts(coords, coord_ring, ring_part[coord_ring], bounds, layer, lambda ids: parts[ids])


def _quad_bounds(corners: np.ndarray) -> np.ndarray:
    """(n, 4) xmin, ymin, xmax, ymax of (n, 4, 2) quads."""
    qx, qy = corners[:, :, 0], corners[:, :, 1]
    return np.stack([_min4(qx), _min4(qy), _max4(qx), _max4(qy)], axis=1)


def _quad_ring_parts(corners: np.ndarray, layer: np.ndarray) -> RingParts:
    """Strictly convex (n, 4, 2) quads as :class:`RingParts`: four corners and the first again."""
    closed = np.concatenate([corners, corners[:, :1]], axis=1).reshape(-1, 2)
    label = np.repeat(np.arange(len(corners)), 5)
    return RingParts(closed, label, label, _quad_bounds(corners), layer, lambda ids: shapely.polygons(corners[ids]))


def _holds_a_centre(bounds: np.ndarray, xs: np.ndarray, ys: np.ndarray) -> np.ndarray:
    """Bool (P,): which (P, 4) bounding boxes hold a cell centre (exact comparisons); a part whose
    box holds none covers none."""
    return (bounds[:, 2] >= xs[0]) & (bounds[:, 0] <= xs[-1]) & (bounds[:, 3] >= ys[0]) & (bounds[:, 1] <= ys[-1])


def rasterise_layers(layers, grid: GridConfig, valid=None, quads=None, rings=None) -> np.ndarray:
    """Bool (C, H, W): layer c's cells whose centre is covered by any geometry of ``layers[c]``
    (:func:`rasterise_layers_packed`, unpacked)."""
    return unpack_grids(rasterise_layers_packed(layers, grid, valid, quads, rings), grid.H, grid.W)


def rasterise_layers_packed(layers, grid: GridConfig, valid=None, quads=None, rings=None) -> np.ndarray:
    """uint8 (C, ceil(H*W/8)): layer c's cells whose centre is covered by any geometry of
    ``layers[c]``, as ``numpy.packbits`` of the row-major bool grid (spec §3's packing), written
    bit-packed directly (the runs of covered cells become whole bytes and two masks).

    All layers go through one vectorised pass (its fixed cost is paid once per call: gen-gt passes
    the layers of a whole batch of samples). ``valid[c]`` True: layer c's geometries are known to
    be valid, non-empty Polygons (no test, no splitting). ``quads[c]`` (optional): more polygons of
    layer c as (n, 4, 2) corner arrays (box footprints), or ``quads = (corners, layer)``: all
    layers' at once, with the layer of each; those :func:`convex_quads` proves strictly convex skip
    shapely altogether (their edges are their corners), the others are made shapely polygons and
    join ``layers[c]``. ``rings`` (optional): more parts as :class:`RingParts` (their
    ``layer`` indexes ``layers``).
    """
    layers = [np.asarray(g, dtype=object).reshape(-1) for g in layers]
    out = np.zeros((len(layers), packed_bytes(grid)), dtype=np.uint8)
    valid = [False] * len(layers) if valid is None else list(valid)
    xs, ys = grid.cell_centres()
    quad_corners, quad_layer = np.zeros((0, 4, 2)), np.zeros(0, dtype=np.int64)
    if isinstance(quads, tuple):  # (corners (n, 4, 2), layer of each (n,))
        quad_corners = np.asarray(quads[0], dtype=np.float64).reshape(-1, 4, 2)
        quad_layer = np.asarray(quads[1], dtype=np.int64).reshape(-1)
        if len(quad_layer) != len(quad_corners) or (len(quad_layer) and not
                                                    (0 <= quad_layer.min() <= quad_layer.max() < len(layers))):
            raise ValueError(f"quads: {len(quad_corners)} corner sets need as many layer indices below {len(layers)}")
    elif quads is not None:
        if len(quads) != len(layers):
            raise ValueError(f"{len(quads)} quad lists for {len(layers)} layers")
        corners = [np.asarray(q, dtype=np.float64).reshape(-1, 4, 2) for q in quads]
        quad_corners = np.concatenate(corners)
        quad_layer = np.repeat(np.arange(len(corners)), [len(q) for q in corners])
    if len(quad_corners):
        # A quad whose bounding box holds no cell centre cannot cover one, nor can the pieces that
        # make_valid makes of it (they lie in its convex hull): dropped first (exact comparisons).
        near = _holds_a_centre(_quad_bounds(quad_corners), xs, ys)
        quad_corners, quad_layer = quad_corners[near], quad_layer[near]
        convex = convex_quads(quad_corners)
        if not convex.all():  # degenerate or not provably convex: the shapely way (make_valid and all)
            other = np.flatnonzero(~convex)
            extra = shapely.polygons(quad_corners[other])
            for c in range(len(layers)):
                mine = extra[quad_layer[other] == c]
                if mine.size:
                    layers[c] = np.concatenate([layers[c], mine])
                    valid[c] = False
            quad_corners, quad_layer = quad_corners[convex], quad_layer[convex]
    # Layers known valid hold valid non-empty Polygons already: used as they are. The others are
    # split into valid Polygon parts.
    pieces, piece_layer = [], []
    for c, geoms in enumerate(layers):
        if valid[c]:
            pieces.append(geoms)
            piece_layer.append(np.full(len(geoms), c, dtype=np.int64))
        elif len(geoms):
            got, labels = polygon_parts(geoms, np.full(len(geoms), c, dtype=np.int64))
            pieces.append(got)
            piece_layer.append(labels)
    parts = np.concatenate(pieces) if pieces else np.zeros(0, dtype=object)
    part_layer = np.concatenate(piece_layer) if piece_layer else np.zeros(0, dtype=np.int64)

    # The shapely parts whose bounding box holds a cell centre (exact comparisons), the quads (near
    # ones only, see above) and the given ring parts.
    bounds = shapely.bounds(parts).reshape(-1, 4)
    near = _holds_a_centre(bounds, xs, ys)
    groups = []
    if near.any():
        groups.append(_shapely_ring_parts(parts[near], bounds[near], part_layer[near]))
    if len(quad_corners):
        groups.append(_quad_ring_parts(quad_corners, quad_layer))
    if rings is not None and len(rings.bounds):
        groups.append(rings)  # a part whose box holds no centre changes no cell (not worth a filter)
    if not groups:
        return out

    # All groups as one set of rings; parts numbered group after group.
    first_part = np.cumsum([0] + [len(g.bounds) for g in groups])
    ring_offset = np.cumsum([0] + [int(g.ring.max()) + 1 if len(g.ring) else 0 for g in groups])
    vertices = np.concatenate([g.vertices for g in groups])
    vertex_part = np.concatenate([g.part + o for g, o in zip(groups, first_part, strict=False)])
    vertex_ring = np.concatenate([g.ring + o for g, o in zip(groups, ring_offset, strict=False)])
    bounds = np.concatenate([g.bounds for g in groups])
    part_layer = np.concatenate([g.layer for g in groups])
    extent = float(np.abs(vertices).max()) if vertices.size else 0.0

    def exact(part, x, y):
        """GEOS's covers for (part, centre) pairs, group by group (each part's shapely Polygon made once)."""
        hit = np.zeros(len(part), dtype=bool)
        for g, lo, hi in zip(groups, first_part[:-1], first_part[1:], strict=True):
            mine = (part >= lo) & (part < hi)
            if mine.any():
                wanted, inverse = np.unique(part[mine] - lo, return_inverse=True)
                hit[mine] = shapely.intersects_xy(np.asarray(g.shapes(wanted), dtype=object)[inverse], x[mine], y[mine])
        return hit

    _scanline(out, vertices, vertex_part, vertex_ring, bounds, part_layer, extent, exact, grid)
    return out


def _min4(a: np.ndarray) -> np.ndarray:
    """Row minima of an (N, 4) array (pairwise: faster than a reduction over a short axis)."""
    return np.minimum(np.minimum(a[:, 0], a[:, 1]), np.minimum(a[:, 2], a[:, 3]))


def _max4(a: np.ndarray) -> np.ndarray:
    """Row maxima of an (N, 4) array."""
    return np.maximum(np.maximum(a[:, 0], a[:, 1]), np.maximum(a[:, 2], a[:, 3]))


def _rank(xs: np.ndarray, v: np.ndarray, x0: float, dx: float) -> np.ndarray:
    """``np.searchsorted(xs, v, "left")`` (the centres ``xs[i] < v``) for the evenly spaced cell
    centres ``xs = x0 + (i + 0.5) dx`` of :meth:`GridConfig.cell_centres`: an estimate by arithmetic, then
    exact comparisons with the neighbouring centres put it right (the estimate is off by far less
    than one index). NaN counts as above every centre, as in searchsorted."""
    n = len(xs)
    k = np.fmax(np.fmin(np.ceil((v - x0) / dx - 0.5), n), 0).astype(np.int64)  # fmin: NaN -> n
    # upper[k] = xs[k], the first centre not counted; lower[k] = xs[k - 1], the last one counted;
    # NaN past the ends, which compares False with everything
    upper = np.append(xs, np.nan)
    k += (upper[k] < v)
    lower = np.concatenate([[np.nan], xs])
    k -= (lower[k] >= v)
    return k


def _compact(ids: np.ndarray, n: int) -> tuple:
    """``np.unique(ids, return_inverse=True)`` for integers in ``[0, n)``, by a table of size n
    (no sort)."""
    present = np.zeros(n, dtype=bool)
    present[ids] = True
    position = np.cumsum(present) - 1
    return np.flatnonzero(present), position[ids]


def _set_bit_ranges(buf: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> None:
    """Set bits ``[lo, hi)`` of the flat uint8 ``buf`` (bit k: byte k // 8, value 0x80 >> k % 8, as
    ``numpy.packbits`` orders them), for every range (empty where ``hi <= lo``): whole bytes
    assigned, the partial first and last byte of a range OR-ed (ranges may share a byte)."""
    keep = hi > lo
    lo, hi = lo[keep], hi[keep]
    first, last = lo >> 3, (hi - 1) >> 3
    head = (0xFF >> (lo & 7)).astype(np.uint8)
    tail = ((0xFF << (7 - ((hi - 1) & 7))) & 0xFF).astype(np.uint8)
    one = first == last
    head[one] &= tail[one]
    many = ~one
    _or_bytes(buf, np.concatenate([first, last[many]]), np.concatenate([head, tail[many]]))
    buf[flat_ranges(first[many] + 1, last[many])] = 0xFF


def _or_bytes(buf: np.ndarray, index: np.ndarray, mask: np.ndarray) -> None:
    """``buf[index] |= mask`` with repeated indices OR-ed together (``np.bitwise_or.at``'s result):
    one gather-or-scatter, where a repeated byte keeps only one writer's bits; then the few
    entries whose bits are missing, by ``np.bitwise_or.at`` (faster than it alone on a batch's partial
    bytes: docs/gen-gt.md)."""
    buf[index] = buf[index] | mask
    lost = (buf[index] & mask) != mask
    if lost.any():
        np.bitwise_or.at(buf, index[lost], mask[lost])


def _set_bits(buf: np.ndarray, bits: np.ndarray) -> None:
    """Set single bits of the flat uint8 ``buf`` (packbits order, as :func:`_set_bit_ranges`)."""
    _or_bytes(buf, bits >> 3, (0x80 >> (bits & 7)).astype(np.uint8))


def _unique(a: np.ndarray) -> np.ndarray:
    """``np.unique(a)`` of a 1-D integer array by one sort (numpy's own touches ``np.ma``, whose
    first import costs ~20 ms inside the first batch)."""
    a = np.sort(a)
    return a[np.concatenate([[True], a[1:] != a[:-1]])] if a.size else a


def _sorted_groups(keys: np.ndarray, u: np.ndarray) -> tuple:
    """``keys`` and ``u`` ordered by key, and each key group's start and size. One stable sort of
    the keys (runs of them come ordered already: edge by edge, row by row). Groups of more than two
    are then ordered by u too (``np.lexsort((u, keys))``'s order, up to ties), those of one size
    at a time; pairs, most groups, are left as they come: the fill takes the lesser and the
    greater of each."""
    order = np.argsort(keys, kind="stable")
    keys, u = keys[order], u[order]
    if not keys.size:
        return keys, u, np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    starts = np.flatnonzero(np.concatenate([[True], keys[1:] != keys[:-1]]))
    count = np.diff(np.append(starts, len(keys)))
    sizes = _unique(count[count > 2])
    if len(sizes) > 32:  # many distinct sizes (polygons with many holes): one two-key sort
        big = count > 2
        idx = flat_ranges(starts[big], starts[big] + count[big])
        u[idx] = u[idx][np.lexsort((u[idx], keys[idx]))]
    else:  # the groups of each size as the rows of one array, sorted along them (5x a lexsort)
        for size in sizes.tolist():
            idx = (starts[count == size][:, None] + np.arange(size)).reshape(-1)
            u[idx] = np.sort(u[idx].reshape(-1, size), axis=1).reshape(-1)
    return keys, u, starts, count


def _scanline(out, vertices, vertex_part, vertex_ring, bounds, part_layer, extent: float, exact,
              grid: GridConfig) -> None:
    """The even-odd scanline over the grid rows for parts given as closed rings of ``vertices``
    (V, 2) (ring and part of each; an edge joins consecutive vertices of one ring; bounds (P, 4),
    layer per part); ``exact(part, x, y)`` decides the cells within the error band. Sets the
    covered cells' bits in ``out``, uint8 (C, ceil(H*W/8)) in ``numpy.packbits`` order."""
    H, W = grid.H, grid.W
    xs, ys = grid.cell_centres()
    y0, dy = grid.ybound[0], grid.ybound[2]

    # Error bound (metres) of a computed crossing y and of the centre/index arithmetic. A crossing
    # y1 + (x - x1) * ((y2 - y1) / (x2 - x1)) has |x - x1| <= |x2 - x1|, so its absolute error is
    # below ~8 eps * S whatever the slope; 64 eps * S leaves a wide margin.
    scale = 1.0 + max(extent, *(abs(v) for v in grid.xbound + grid.ybound))
    tol = 64.0 * _EPS * scale
    band = tol / dy  # the same bound in index units of j

    # Each vertex's rank: the centre lines left of it (xs[i] < x). An edge crosses the centre lines
    # xs[i] with min(x) <= xs[i] < max(x) (half-open: the even-odd rule), i.e. the rows from the
    # lower of its two ranks to the higher: only edges whose ranks differ cross any (most map edges
    # are shorter than a cell and cross none); the others are not looked at again.
    vx = vertices[:, 0]
    rank = _rank(xs, vx, grid.xbound[0], grid.xbound[2])
    ra, rb = rank[:-1], rank[1:]
    cross = np.flatnonzero((ra != rb) & (vertex_ring[:-1] == vertex_ring[1:]))
    p1, p2 = vertices[cross], vertices[cross + 1]
    edge_part = vertex_part[cross]
    r0 = np.minimum(ra[cross], rb[cross])  # active rows r0 <= i < r1
    r1 = np.maximum(ra[cross], rb[cross])

    # Edges wholly above the centres' y range never change a centre's parity (counted from below):
    # dropped. Edges wholly below only flip it: counted per (part, row), they become one virtual
    # crossing under the grid when odd. Only the edges in between get their crossing y computed.
    ey_lo = np.minimum(p1[:, 1], p2[:, 1])
    ey_hi = np.maximum(p1[:, 1], p2[:, 1])
    above = ey_lo > ys[-1] + tol
    below = ey_hi < ys[0] - tol
    mid = ~(above | below)
    virtual_keys, virtual_u = [], []
    for side, at in ((below, -2.0), (above, W + 1.0)):
        if side.any():
            # only the parts that have such edges: a row-difference count per (part, row), compacted
            touched, local = _compact(edge_part[side], len(bounds))
            stride = H + 1
            diff = np.bincount(local * stride + r0[side], minlength=len(touched) * stride)
            diff -= np.bincount(local * stride + r1[side], minlength=len(touched) * stride)
            odd_local = np.flatnonzero(np.cumsum(diff).reshape(len(touched), stride)[:, :H] % 2 == 1)
            odd = touched[odd_local // H] * H + odd_local % H  # part * H + row
            virtual_keys.append(odd)
            virtual_u.append(np.full(len(odd), at))

    # Rows where a vertex sits (or a vertical edge runs) within tol of the centre line: decided
    # exactly, whole. The nearest centre lines of a vertex are xs[rank - 1] < x <= xs[rank].
    pad = np.concatenate([[-np.inf], xs, [np.inf]])
    near_lo = vx - pad[rank] <= tol  # xs[rank - 1]
    near_hi = pad[rank + 1] - vx <= tol  # xs[rank]
    on = np.flatnonzero(near_lo | near_hi)  # rare: only those searched on
    lo = np.minimum(np.searchsorted(xs, vx[on] - tol, "left"), np.where(near_lo[on], rank[on] - 1, H))
    hi = np.maximum(np.searchsorted(xs, vx[on] + tol, "right"), np.where(near_hi[on], rank[on] + 1, 0))
    vkeys = _unique(flat_ranges(vertex_part[on] * H + lo, vertex_part[on] * H + hi))

    # Crossings of the middle edges with the centre lines x = xs[i], half-open in x (even-odd rule).
    # Per edge its slope (only edges that cross a centre line: none is vertical), per crossing
    # y1 + (x - x1) * slope: the same operations as computing the slope per crossing.
    active = np.flatnonzero(mid)
    x1, y1 = p1[active, 0], p1[active, 1]
    slope = (p2[active, 1] - y1) / (p2[active, 0] - x1)
    which, rows = _ranges(r0[active], r1[active])
    ycross = y1[which] + (xs[rows] - x1[which]) * slope[which]
    u = (ycross - y0) / dy - 0.5  # crossing position in units of j (cell centres at integers)
    keys = edge_part[active][which] * H + rows  # (part, row) groups
    if virtual_keys:
        keys = np.concatenate([keys] + virtual_keys)
        u = np.concatenate([u] + virtual_u)
    if vkeys.size:
        keep = ~np.isin(keys, vkeys)
        keys, u = keys[keep], u[keep]
    keys, u, starts, count = _sorted_groups(keys, u)
    # Each (part, row) group holds an even number of crossings; guard anyway (then decide exactly).
    if (count % 2).any():
        bad = keys[starts[count % 2 == 1]]
        vkeys = _unique(np.concatenate([vkeys, bad]))
        keep = ~np.isin(keys, bad)
        keys, u = keys[keep], u[keep]

    flat = out.reshape(-1)
    layer_bits = 8 * out.shape[1]  # bit k of layer c's grid is bit c * layer_bits + k of flat
    # Fill the cells strictly inside each crossing interval (consecutive crossings of a group, in
    # order: pairs by their lesser and greater), away from the band: O(cells filled / 8), no pass
    # over the whole grid.
    ua, ub, pkey = np.minimum(u[0::2], u[1::2]), np.maximum(u[0::2], u[1::2]), keys[0::2]
    js = np.maximum(np.floor(ua + band) + 1, 0).astype(np.int64)
    je = np.minimum(np.ceil(ub - band) - 1, W - 1).astype(np.int64) + 1
    base = part_layer[pkey // H] * layer_bits + pkey % H * W
    _set_bit_ranges(flat, base + js, base + je)

    # Uncertain cells: centres within the band of a crossing, and whole vertex rows of a part.
    clo = np.maximum(np.ceil(u - band), 0).astype(np.int64)
    chi = np.minimum(np.floor(u + band), W - 1).astype(np.int64) + 1
    near = np.flatnonzero(chi > clo)  # crossings with a centre in their band (rare)
    ucells = [flat_ranges(keys[near] * W + clo[near], keys[near] * W + chi[near])]  # (part * H + row) * W + j
    if vkeys.size:
        vpart = vkeys // H
        blo = np.maximum(np.ceil((bounds[vpart, 1] - y0) / dy - 0.5 - band), 0).astype(np.int64)
        bhi = np.minimum(np.floor((bounds[vpart, 3] - y0) / dy - 0.5 + band), W - 1).astype(np.int64) + 1
        ucells.append(flat_ranges(vkeys * W + blo, vkeys * W + bhi))
    ucells = np.concatenate(ucells)
    if ucells.size:
        cells = _unique(ucells)  # (part * H + row) * W + j
        part, rest = np.divmod(cells, H * W)
        row, col = np.divmod(rest, W)
        hit = exact(part, xs[row], ys[col])
        _set_bits(flat, part_layer[part[hit]] * layer_bits + row[hit] * W + col[hit])
