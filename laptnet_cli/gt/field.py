"""The field's ground-truth convention (``gen-gt --raster-rule field``): grids drawn the way
Lift-Splat-Shoot and most BEV papers on nuScenes draw them, so that IoUs compare with theirs.

Why a second rule: published IoUs are measured on these labels, not on the cell-centre rule of
spec §2 (:mod:`laptnet_cli.gt.raster`). They sample cell *corners* and fill with ``cv2.fillPoly``
(edges inclusive), so they hold about one more ring of cells around every region: about 3x the
cells of a pedestrian or a cone (docs/gen-gt.md).

- Boxes (:func:`box_grid`), as LSS's ``get_binimg``: the bottom corners in the ego frame of the
  LIDAR_TOP pose with its full rotation, indices ``round((p - [xmin, ymin]) / [dx, dy])`` (numpy,
  half to even), ``cv2.fillPoly`` one box at a time with the corner as (column j, row i).
- Map layers (:func:`map_grid`): the nuScenes devkit's ``NuScenesMap.get_map_mask`` for the patch
  ``(ego x, ego y, xmax - xmin, ymax - ymin)`` at ``heading in degrees - 90`` with ``canvas_size =
  (H, W)``, columns flipped. :func:`map_mask` redoes the devkit's steps one for one (the same GEOS
  intersections, the arithmetic of ``shapely.affinity`` term for term, numpy rounding, the same
  ``cv2.fillPoly`` calls in the same order), so that it equals the devkit bit for bit; only the
  polygons that cannot touch the patch are skipped (an STRtree, where the devkit scans the layer).
- Line layers (:func:`line_grid`): the same patch and canvas, ``get_map_mask``'s line steps
  (:func:`line_mask`): ``cv2.polylines`` of the int32-truncated canvas coordinates, thickness 2;
  a line clipped into several pieces is drawn piece by piece (the devkit's ``mask_for_lines``
  iterates the MultiLineString itself, which shapely 2 refuses).

Arrays in, arrays out: the per-sample glue is :func:`laptnet_cli.gt.targets.sample_grids`.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
import shapely
import shapely.affinity

from laptnet_cli.conventions import GridConfig
from laptnet_cli.errors import LaptnetError

_POLYGON = 3


def check_grid(grid: GridConfig) -> None:
    """LaptnetError unless the grid is centred on the ego, as the field's patches are."""
    (x0, x1, _), (y0, y1, _) = grid.xbound, grid.ybound
    if x0 != -x1 or y0 != -y1:
        raise LaptnetError(f"--raster-rule field: needs a grid centred on the ego (MIN = -MAX), got --xbound "
                           f"{x0:g} {x1:g} and --ybound {y0:g} {y1:g}")


def box_grid(corners, grid: GridConfig) -> np.ndarray:
    """Bool (H, W) of box footprints, LSS style. ``corners``: (N, 4, 2) ego-frame x-y, in ring order."""
    corners = np.asarray(corners, dtype=np.float64).reshape(-1, 4, 2)
    low = np.array([grid.xbound[0], grid.ybound[0]])
    step = np.array([grid.xbound[2], grid.ybound[2]])
    idx = np.round((corners - low) / step).astype(np.int32)
    # A box wholly beyond one side of the grid paints nothing: skipped.
    lo, hi = idx.min(axis=1), idx.max(axis=1)
    inside = (hi[:, 0] >= 0) & (lo[:, 0] < grid.H) & (hi[:, 1] >= 0) & (lo[:, 1] < grid.W)
    img = np.zeros((grid.H, grid.W), dtype=np.uint8)
    for pts in np.ascontiguousarray(idx[inside][:, :, ::-1]):  # cv2 points are (x = column j, y = row i)
        cv2.fillPoly(img, [pts], 1)  # one call per box: cv2 fills several contours even-odd
    return img.astype(bool)


def box_visibility(corners, levels, grid: GridConfig) -> np.ndarray:
    """uint8 (H, W): per cell the highest visibility level (``levels`` (N,), 0-4) of the boxes that
    :func:`box_grid` fills it with, 0 where none (or only boxes of level 0): :func:`box_grid` of the
    boxes of each level (the same fills, so the same cells), the highest level that sets the cell."""
    corners = np.asarray(corners, dtype=np.float64).reshape(-1, 4, 2)
    levels = np.asarray(levels, dtype=np.int64).reshape(-1)
    img = np.zeros((grid.H, grid.W), dtype=np.uint8)
    for level in np.unique(levels[levels > 0]):
        img[box_grid(corners[levels == level], grid)] = level  # ascending: a higher level overwrites
    return img


def patch_of(ego_xy, yaw: float, grid: GridConfig) -> tuple[tuple, float]:
    """``(patch_box, patch_angle)`` of get_map_mask for an ego at ``ego_xy`` heading ``yaw`` (radians)."""
    patch_box = (float(ego_xy[0]), float(ego_xy[1]), grid.xbound[1] - grid.xbound[0], grid.ybound[1] - grid.ybound[0])
    return patch_box, yaw / math.pi * 180.0 - 90.0


def patch_polygon(patch_box, patch_angle: float) -> shapely.Polygon:
    """The patch in global metres, as the devkit's ``get_patch_coord`` builds it (also for STRtree queries)."""
    x, y, h, w = patch_box
    patch = shapely.box(x - w / 2.0, y - h / 2.0, x + w / 2.0, y + h / 2.0)
    return shapely.affinity.rotate(patch, patch_angle, origin=(x, y), use_radians=False)


def _rotation(angle_deg: float, x0: float, y0: float) -> tuple:
    """The 2D matrix ``(a, b, d, e, xoff, yoff)`` of ``shapely.affinity.rotate(g, angle_deg, origin=(x0, y0))``."""
    angle = angle_deg * math.pi / 180.0
    cosp, sinp = math.cos(angle), math.sin(angle)
    cosp = 0.0 if abs(cosp) < 2.5e-16 else cosp
    sinp = 0.0 if abs(sinp) < 2.5e-16 else sinp
    return cosp, -sinp, sinp, cosp, x0 - x0 * cosp + y0 * sinp, y0 - x0 * sinp - y0 * cosp


def _affine(xy: np.ndarray, m: tuple) -> np.ndarray:
    """``shapely.affinity.affine_transform`` on (N, 2) coordinates, the same float operations in the same order."""
    a, b, d, e, xoff, yoff = m
    x, y = xy[:, 0], xy[:, 1]
    return np.stack([a * x + b * y + xoff, d * x + e * y + yoff]).T


def _clip(geoms: np.ndarray, patch) -> np.ndarray:
    """``geoms[k].intersection(patch)``. GEOS refuses some invalid polygons (the devkit then raises):
    those are clipped after ``shapely.make_valid``."""
    try:
        return shapely.intersection(geoms, patch)
    except shapely.errors.GEOSException:
        out = np.empty(len(geoms), dtype=object)
        for k, g in enumerate(geoms):
            try:
                out[k] = shapely.intersection(g, patch)
            except shapely.errors.GEOSException:
                out[k] = shapely.intersection(shapely.make_valid(g), patch)
        return out


def _as_multi(geoms: np.ndarray) -> np.ndarray:
    """Polygons wrapped into one-part MultiPolygons, as the devkit does before its next step."""
    single = shapely.get_type_id(geoms) == _POLYGON
    if single.any():
        geoms = geoms.copy()
        geoms[single] = shapely.multipolygons(geoms[single][:, None])
    return geoms


def map_mask(polygons, patch_box, patch_angle: float, canvas_size) -> np.ndarray:
    """uint8 (rows, cols): the devkit's ``get_map_mask(patch_box, patch_angle, [layer], canvas_size)[0]``
    for one polygon layer, ``polygons`` (global metres) being what it iterates over, in its order.

    Steps (``NuScenesMap._get_layer_polygon`` then ``_polygon_geom_to_mask``): clip to the rotated
    patch, rotate by ``-patch_angle`` about its centre, translate the centre to 0, clip again to the
    local patch, shift by half the patch, scale to the canvas, round to int; then per polygon in
    turn ``cv2.fillPoly`` of its exteriors with 1 and of its holes with 0. Row r samples local v =
    ``-h/2 + r h/rows``, column k local u = ``-w/2 + k w/cols`` (cell corners, edges inclusive).
    """
    rows, cols = int(canvas_size[0]), int(canvas_size[1])
    mask = np.zeros((rows, cols), dtype=np.uint8)
    geoms = np.asarray(polygons, dtype=object).reshape(-1)
    if geoms.size == 0:
        return mask
    px, py, h, w = patch_box
    geoms = _clip(geoms, patch_polygon(patch_box, patch_angle))
    geoms = geoms[~shapely.is_empty(geoms)]
    to_local = _rotation(-patch_angle, px, py)
    geoms = shapely.transform(geoms, lambda xy: _affine(_affine(xy, to_local), (1.0, 0.0, 0.0, 1.0, -px, -py)))
    geoms = _clip(_as_multi(geoms), patch_polygon((0.0, 0.0, h, w), 0.0))
    geoms = geoms[~shapely.is_empty(geoms)]
    if geoms.size == 0:
        return mask
    geoms = _to_canvas(geoms, h, w, rows, cols)

    # Rings of every polygon part, rounded once; then the fills, geometry by geometry.
    parts, part_geom = shapely.get_parts(geoms, return_index=True)
    keep = shapely.get_type_id(parts) == _POLYGON  # lines and points of a collection cover nothing
    parts, part_geom = parts[keep], part_geom[keep]
    rings, ring_part = shapely.get_rings(parts, return_index=True)
    first = np.r_[True, ring_part[1:] != ring_part[:-1]]  # get_rings lists the exterior first
    coords, coord_ring = shapely.get_coordinates(rings, return_index=True)
    points = np.split(coords.round().astype(np.int32), np.flatnonzero(np.diff(coord_ring)) + 1)
    ring_geom = part_geom[ring_part]
    bounds = np.searchsorted(ring_geom, np.arange(len(geoms) + 1))
    for g in range(len(geoms)):
        k = np.arange(bounds[g], bounds[g + 1])
        if k.size:
            cv2.fillPoly(mask, [points[r] for r in k[first[k]]], 1)
            holes = k[~first[k]]
            if holes.size:
                cv2.fillPoly(mask, [points[r] for r in holes], 0)
    return mask


def map_grid(polygons, ego_xy, yaw: float, grid: GridConfig) -> np.ndarray:
    """Bool (H, W) of a map layer, the field's way: :func:`map_mask` of the ego's patch, columns flipped.

    Then row i samples ego ``x = xmin + i dx`` and column j ego ``y = ymin + (j + 1) dy``: one
    column to the right of :func:`box_grid`'s ``y = ymin + j dy``, as in the field's code.
    """
    patch_box, patch_angle = patch_of(ego_xy, yaw, grid)
    return np.flip(map_mask(polygons, patch_box, patch_angle, (grid.H, grid.W)), axis=-1).astype(bool)


def _to_canvas(geoms: np.ndarray, h: float, w: float, rows: int, cols: int) -> np.ndarray:
    """The devkit's last two affine steps of a mask (``_polygon_geom_to_mask`` / ``_line_geom_to_mask``):
    patch-local metres, centre at 0, moved by (w/2, h/2) and scaled to the (rows, cols) canvas."""
    shift = (1.0, 0.0, 0.0, 1.0, -0.0 + w / 2.0, -0.0 + h / 2.0)
    scale = (cols / w, 0.0, 0.0, rows / h, 0.0, 0.0)
    return shapely.transform(geoms, lambda xy: _affine(_affine(xy, shift), scale))


def _lines_to_local(lines, patch_box, patch_angle: float) -> np.ndarray:
    """``_get_layer_line``: each line clipped to the rotated patch, rotated by ``-patch_angle`` about
    its centre and moved to put the centre at 0 (empty results dropped)."""
    geoms = np.asarray(lines, dtype=object).reshape(-1)
    if geoms.size == 0:
        return geoms
    geoms = geoms[~shapely.is_empty(geoms)]  # lines without nodes are skipped
    px, py, _, _ = patch_box
    geoms = shapely.intersection(geoms, patch_polygon(patch_box, patch_angle))
    geoms = geoms[~shapely.is_empty(geoms)]
    to_local = _rotation(-patch_angle, px, py)
    return shapely.transform(geoms, lambda xy: _affine(_affine(xy, to_local), (1.0, 0.0, 0.0, 1.0, -px, -py)))


def line_mask(lines, patch_box, patch_angle: float, canvas_size) -> np.ndarray:
    """uint8 (rows, cols): the devkit's ``get_map_mask(patch_box, patch_angle, [layer], canvas_size)[0]``
    for one line layer, ``lines`` (global LineStrings) being its records' lines.

    Steps (``_get_layer_line`` then ``_line_geom_to_mask``): clip to the rotated patch, rotate and
    translate as for polygons, clip to the local patch, shift by half the patch, scale to the
    canvas, then ``cv2.polylines(mask, [coords.astype(int32)], False, 1, 2)`` per line (int32:
    truncation toward zero, as ``np.asarray(coords, np.int32)``); a multi-part result part by part.
    Every line paints 1, so their order does not matter.
    """
    rows, cols = int(canvas_size[0]), int(canvas_size[1])
    mask = np.zeros((rows, cols), dtype=np.uint8)
    _, _, h, w = patch_box
    geoms = _lines_to_local(lines, patch_box, patch_angle)
    if geoms.size == 0:
        return mask
    geoms = shapely.intersection(geoms, patch_polygon((0.0, 0.0, h, w), 0.0))
    geoms = geoms[~shapely.is_empty(geoms)]
    if geoms.size == 0:
        return mask
    geoms = _to_canvas(geoms, h, w, rows, cols)
    parts = shapely.get_parts(geoms)  # a MultiLineString (or a collection) piece by piece
    parts = parts[~shapely.is_empty(parts)]
    coords, index = shapely.get_coordinates(parts, return_index=True)
    pts = np.split(coords.astype(np.int32), np.flatnonzero(np.diff(index)) + 1)
    for c in pts:
        cv2.polylines(mask, [c.reshape(-1, 2)], False, 1, 2)
    return mask


def line_grid(lines, ego_xy, yaw: float, grid: GridConfig) -> np.ndarray:
    """Bool (H, W) of a line layer, the field's way: :func:`line_mask` of the ego's patch, columns
    flipped (as :func:`map_grid`)."""
    patch_box, patch_angle = patch_of(ego_xy, yaw, grid)
    return np.flip(line_mask(lines, patch_box, patch_angle, (grid.H, grid.W)), axis=-1).astype(bool)
