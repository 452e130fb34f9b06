"""The ground truth of one sample (spec §3): its boxes and map polygons moved into the grid frame
in float64, then rasterised by the cell-centre rule of :mod:`laptnet_cli.gt.raster` (``exact``), or
drawn the field's way by :mod:`laptnet_cli.gt.field` (``field``)."""

from __future__ import annotations

import numpy as np
import shapely

from laptnet_cli.conventions import BOX_CLASSES, LIDAR_CHANNEL, GridConfig, is_box_class
from laptnet_cli.frames import global_from_grid_many
from laptnet_cli.geometry import quaternion_to_rotation, yaw_of_quaternion
from laptnet_cli.gt import field
from laptnet_cli.gt.format import unpack_grids
from laptnet_cli.gt.raster import RingParts, flat_ranges, rasterise_layers_packed

#: Signs of the bottom corners of a box in its own frame, along its length (x, its heading) and width.
_ALONG = np.array([[1.0, -1.0, -1.0, 1.0]])
_ACROSS = np.array([[1.0, 1.0, -1.0, -1.0]])


def box_footprints(translation, size, rotation, global_from_bev, counts=None) -> np.ndarray:
    """(N, 4, 2) grid-frame x-y of the bottom corners of 3D boxes given in the global frame.

    ``size`` is nuScenes' ``[width, length, height]`` (length along the box's x, its heading);
    ``rotation`` (N, 4) wxyz; ``global_from_bev`` the grid frame (:func:`laptnet_cli.frames.global_from_grid`).
    Float64 throughout, and the ego position is subtracted before any rotation, so that
    thousands-of-metres global coordinates cost no precision. Several samples at once: ``counts``
    boxes of each, ``global_from_bev`` a list of their frames. Elementwise products and sums in a
    fixed order (no BLAS call, whose kernels may fuse them differently from machine to machine),
    so a box's corners do not depend on the batch or the machine.
    """
    translation = np.asarray(translation, dtype=np.float64).reshape(-1, 3)
    size = np.asarray(size, dtype=np.float64).reshape(-1, 3)
    n = len(translation)
    mats = [np.asarray(global_from_bev, dtype=np.float64)] if counts is None else \
        [np.asarray(m, dtype=np.float64) for m in global_from_bev]
    counts = np.array([n] if counts is None else counts, dtype=np.int64)
    if n == 0:
        return np.zeros((0, 4, 2))
    rot = quaternion_to_rotation(np.asarray(rotation, dtype=np.float64).reshape(-1, 4))  # (N, 3, 3)
    frame = np.repeat(np.stack(mats), counts, axis=0)  # (N, 4, 4) each box's grid frame
    # Per global axis i, (N, 4) over the corners: R @ (+-L/2, +-W/2, -H/2) as three terms (the box's
    # axes scaled to half its length and width, and its bottom), then the centre relative to the ego.
    half_l, half_w, down = 0.5 * size[:, 1:2], 0.5 * size[:, 0:1], -0.5 * size[:, 2:3]
    relative = [((_ALONG * (rot[:, i, 0:1] * half_l) + _ACROSS * (rot[:, i, 1:2] * half_w)) + rot[:, i, 2:3] * down)
                + (translation[:, i:i + 1] - frame[:, i, 3:4]) for i in range(3)]
    # R_grid^T (p - t), its x and y rows: column k of the grid rotation dotted with each corner
    out = np.empty((n, 4, 2))
    for k in range(2):
        m = frame[:, :3, k:k + 1]  # (N, 3, 1)
        out[:, :, k] = (relative[0] * m[:, 0] + relative[1] * m[:, 1]) + relative[2] * m[:, 2]
    return out


def _grid_patches(grid: GridConfig, frames) -> np.ndarray:
    """Per grid frame, the grid's rectangle (one cell wider on each side) in global metres, for the
    map's STRtree query: (B,) shapely Polygons, made in one call."""
    x0, x1, dx = grid.xbound
    y0, y1, dy = grid.ybound
    corners = np.array([[x0 - dx, y0 - dy], [x1 + dx, y0 - dy], [x1 + dx, y1 + dy], [x0 - dx, y1 + dy]])
    frames = np.asarray(frames, dtype=np.float64).reshape(-1, 4, 4)
    # R[:2, :2] @ corner + t for each frame (the grid's plane is z = 0): (B, 4, 2)
    moved = np.einsum("bij,kj->bki", frames[:, :2, :2], corners) + frames[:, None, :2, 3]
    return shapely.polygons(moved)


def _kept_boxes(dataset, samples, min_visibility: int) -> tuple:
    """The samples' boxes with ``visibility >= min_visibility``, in sample then annotation order:
    translation, size, rotation (arrays), the box class code of each (:data:`BOX_CODES`, -1 for
    none), the number kept per sample and the visibility level of each (0-4, 0: an empty token)."""
    translation, size, rotation, visibility, category, counts = dataset.box_columns_many([s.token for s in samples])
    keep = visibility >= min_visibility
    class_of = _box_class_codes(dataset.category_names())  # per distinct category name
    kept = np.bincount(np.repeat(np.arange(len(counts)), counts)[keep], minlength=len(counts))
    return translation[keep], size[keep], rotation[keep], class_of[category[keep]], kept, visibility[keep]


#: Visibility levels of a box (spec §3): 0 (an empty token), 1-4.
LEVELS = 5


#: A code per box class (-1: none), and the code of each category name seen so far.
BOX_CODES = {name: k for k, name in enumerate(BOX_CLASSES)}
_CATEGORY_CODES: dict[str, int] = {}


def _box_class_codes(categories) -> np.ndarray:
    """(N,) int: the box class of each category name (the first prefix that matches; -1 for none),
    looked up once per distinct name."""
    codes = _CATEGORY_CODES
    for c in set(categories) - codes.keys():
        codes[c] = next((BOX_CODES[n] for n, prefix in BOX_CLASSES.items() if c.startswith(prefix)), -1)
    return np.fromiter((codes[c] for c in categories), np.int64, len(categories))


def sample_grids(dataset, sample, classes, grid: GridConfig, min_visibility: int = 0,
                 raster_rule: str = "exact") -> dict:
    """The bool (H, W) ground-truth grid of every class for one sample (spec §3), by ``raster_rule``."""
    return dict(zip(classes, batch_grids(dataset, [sample], classes, grid, min_visibility, raster_rule)[0],
                    strict=True))


def visibility_classes(classes) -> list:
    """The classes that get a visibility column (spec §3): the box classes, in class order."""
    return [name for name in classes if is_box_class(name)]


def batch_grids(dataset, samples, classes, grid: GridConfig, min_visibility: int = 0,
                raster_rule: str = "exact", packed: bool = False, visibility: bool = False):
    """Bool (B, C, H, W) grids of B samples: ``[b]`` is sample b's (C, H, W); ``packed``: uint8
    (B, C, ceil(H*W/8)), each grid as ``numpy.packbits`` of it (spec §3), as gen-gt writes them.
    ``visibility``: ``(grids, vis)`` with vis uint8 (B, V, H, W) for the V classes of
    :func:`visibility_classes`: per cell the highest visibility level of the boxes that set it, 0
    where none (spec §3), by the same rule as the grid.

    Exact rule: the polygons of all the samples go through one :func:`rasterise_layers_packed`
    call (its fixed per-call cost, most of it for a single sample, is paid once per batch; cells do
    not depend on the batch). Each box is rasterised once, into the layer of its class and
    visibility level; a box class's grid is the OR of its levels' (the same cells: a cell is set
    iff some box covers its centre), its visibility the highest level set.
    """
    B, C = len(samples), len(classes)
    H, W = grid.H, grid.W
    vis_names = visibility_classes(classes)
    if raster_rule == "field":
        made = [field_sample_grids(dataset, s, classes, grid, min_visibility, visibility=True) for s in samples]
        grids = np.stack([np.stack([g[name] for name in classes]) for g, _ in made]).reshape(B, C, H, W)
        vis = np.stack([np.stack([v[name] for name in vis_names]) if vis_names else np.zeros((0, H, W), np.uint8)
                        for _, v in made]).reshape(B, len(vis_names), H, W)
        out = np.packbits(grids.reshape(B, C, -1), axis=2) if packed else grids
        return (out, vis) if visibility else out
    quads, rings = _batch_inputs(dataset, samples, classes, grid, min_visibility)
    n_layers = C + LEVELS * len(vis_names)
    out = rasterise_layers_packed([()] * (B * n_layers), grid, None, quads, rings).reshape(B, n_layers, -1)
    levels = out[:, C:].reshape(B, len(vis_names), LEVELS, -1)  # (B, V, levels, nbytes)
    columns = [c for c, name in enumerate(classes) if is_box_class(name)]
    out = out[:, :C]
    out[:, columns] = np.bitwise_or.reduce(levels, axis=2)
    vis = None
    if visibility:
        bits = unpack_grids(levels.reshape(-1, levels.shape[-1]), H, W).reshape(B, len(vis_names), LEVELS, H, W)
        vis = (bits * np.arange(LEVELS, dtype=np.uint8)[:, None, None]).max(axis=2).astype(np.uint8)  # (B, V, H, W)
    if not packed:
        out = unpack_grids(out.reshape(B * C, -1), H, W).reshape(B, C, H, W)
    return (out, vis) if visibility else out


def _batch_inputs(dataset, samples, classes, grid: GridConfig, min_visibility: int) -> tuple:
    """The batch's box footprints (corner arrays, and the layer ``sample * C + class`` of each) and
    its map polygons as one :class:`RingParts`, grid frame. Batched where the result
    per sample cannot change: one footprint computation for all boxes, one STRtree query per layer
    and location."""
    frames = global_from_grid_many(dataset, [s.token for s in samples])  # (B, 4, 4)
    vis_names = visibility_classes(classes)
    n_classes = len(classes) + LEVELS * len(vis_names)  # layers per sample: the classes, then (box class, level)
    quads = (np.zeros((0, 4, 2)), np.zeros(0, dtype=np.int64))
    if vis_names:
        translation, size, rotation, box_class, counts, level = _kept_boxes(dataset, samples, min_visibility)
        # each box's layer: its sample's, at its class's and level's place (-1: a class not asked for)
        column = np.full(len(BOX_CODES), -1)
        for v, name in enumerate(vis_names):
            column[BOX_CODES[name]] = len(classes) + LEVELS * v
        place = np.where(box_class >= 0, column[box_class], -1)
        wanted = place >= 0
        sample = np.repeat(np.arange(len(samples)), counts)
        # corner arrays for the rasteriser (no shapely for them), only of the boxes wanted
        corners = box_footprints(translation[wanted], size[wanted], rotation[wanted], frames,
                                 np.bincount(sample[wanted], minlength=len(samples)))
        quads = (corners, sample[wanted] * n_classes + place[wanted] + level[wanted])
    map_classes = [(c, name) for c, name in enumerate(classes) if not is_box_class(name)]
    found = []  # (flat layer, class, sample per candidate, polygon index per candidate)
    if map_classes:
        patches = _grid_patches(grid, frames)
        by_location: dict[str, list[int]] = {}
        for b, sample in enumerate(samples):
            by_location.setdefault(sample.location, []).append(b)
        for location, members in by_location.items():
            expansion = dataset.map(location)
            for c, name in map_classes:
                which, index = expansion.query_index_many(name, patches[members])
                found.append((expansion.flat(name), c, np.asarray(members)[which], index))
    return quads, map_ring_parts(found, frames, n_classes)


def map_ring_parts(found, frames, n_classes: int) -> RingParts:
    """Map polygons moved into their samples' grid frames, as the rasteriser's :class:`RingParts`.

    ``found``: ``(flat, c, sample, index)`` chunks, ``flat`` a layer's
    :meth:`~laptnet_cli.nuscenes.maps.MapExpansion.flat` arrays, ``index`` the polygons (in layer
    order within each sample, samples ascending) for ``sample`` (per polygon) and class ``c``; part
    k goes to layer ``sample * n_classes + c``. Coordinates are moved by ``R^T (p - t)``
    (:func:`_moved_coords`, float64), without a shapely geometry per sample.
    """
    vertices, ring, part, layer, chunks = [], [], [], [], []
    n_parts = n_rings = 0
    for (polygons, coords, ring_start, offsets), c, sample, index in found:
        if not len(index):
            continue
        lo, hi = offsets[index], offsets[index + 1]
        taken = flat_ranges(lo, hi)  # the polygons' coordinates, polygon after polygon
        count = hi - lo
        vertices.append(_moved_coords(coords[taken], frames, np.repeat(sample, count)))
        labels = np.cumsum(ring_start[taken]) - 1
        ring.append(labels + n_rings)
        part.append(np.repeat(np.arange(n_parts, n_parts + len(index)), count))
        layer.append(sample * n_classes + c)
        chunks.append(polygons[index])
        n_parts += len(index)
        n_rings += int(labels[-1]) + 1
    if not n_parts:
        return RingParts(np.zeros((0, 2)), *(np.zeros(0, dtype=np.int64),) * 2, np.zeros((0, 4)),
                         np.zeros(0, dtype=np.int64), lambda ids: np.zeros(0, dtype=object))
    vertices = np.concatenate(vertices)
    part = np.concatenate(part)
    starts = np.flatnonzero(np.concatenate([[True], part[1:] != part[:-1]]))  # every part has vertices
    x, y = vertices[:, 0], vertices[:, 1]
    bounds = np.stack([np.minimum.reduceat(x, starts), np.minimum.reduceat(y, starts),
                       np.maximum.reduceat(x, starts), np.maximum.reduceat(y, starts)], axis=1)
    objects = np.concatenate(chunks)

    def shapes(ids):
        """The parts' shapely Polygons in the grid frame: their own geometry with the moved coordinates."""
        taken = flat_ranges(starts[ids], np.append(starts, len(part))[ids + 1])
        return shapely.transform(objects[ids], lambda _: vertices[taken])

    return RingParts(vertices, np.concatenate(ring), part, bounds, np.concatenate(layer), shapes)


def _moved_coords(xy: np.ndarray, frames, sample: np.ndarray) -> np.ndarray:
    """Global x-y (n, 2) -> grid frame of ``frames[sample[k]]`` for each row k: ``R^T (p - t)``
    with the frame's heading, float64, elementwise in a fixed order (no BLAS call, whose kernels
    may fuse the products differently from machine to machine)."""
    mats = np.asarray(frames, dtype=np.float64).reshape(-1, 4, 4)  # (B, 4, 4)
    r00, r01, r10, r11, tx, ty = (np.ascontiguousarray(mats[:, i, j])[sample]
                                  for i, j in ((0, 0), (0, 1), (1, 0), (1, 1), (0, 3), (1, 3)))
    dx, dy = xy[:, 0] - tx, xy[:, 1] - ty
    out = np.empty_like(xy)
    out[:, 0] = dx * r00 + dy * r10
    out[:, 1] = dx * r01 + dy * r11
    return out


def field_sample_grids(dataset, sample, classes, grid: GridConfig, min_visibility: int = 0,
                       visibility: bool = False):
    """The field rule's grids of one sample (:mod:`laptnet_cli.gt.field`): boxes in the ego frame of the
    LIDAR_TOP pose with its full rotation, map layers in the patch of its position and heading.
    ``visibility``: ``(grids, {box class: uint8 (H, W)})``, the levels by :func:`field.box_visibility`."""
    lidar = dataset.channel_data(sample.token, LIDAR_CHANNEL)
    out, vis = {}, {}
    if any(is_box_class(name) for name in classes):
        translation, size, rotation, box_class, _, level = _kept_boxes(dataset, [sample], min_visibility)
        corners = box_footprints(translation, size, rotation, lidar.global_from_ego())
    yaw = float(yaw_of_quaternion(lidar.ego_rotation))
    ego_xy = lidar.ego_translation[:2]
    patch = field.patch_polygon(*field.patch_of(ego_xy, yaw, grid))
    for name in classes:
        if is_box_class(name):
            mine = box_class == BOX_CODES[name]
            out[name] = field.box_grid(corners[mine], grid)
            if visibility:
                vis[name] = field.box_visibility(corners[mine], level[mine], grid)
            continue
        # What the devkit iterates over: the whole layer in record order, the invalid polygons
        # skipped except in drivable_area; the STRtree only drops those that cannot meet the patch.
        polygons, valid, tree = dataset.map(sample.location).as_defined(name)
        index = np.sort(tree.query(patch))
        if name != "drivable_area":
            index = index[valid[index]]
        out[name] = field.map_grid(polygons[index], ego_xy, yaw, grid)
    return (out, vis) if visibility else out


def prepare_map_layers(dataset, samples, classes, raster_rule: str = "exact") -> dict:
    """Load every map layer the samples need (and its STRtree) once, before workers fork; map files
    and layers are checked here, before anything is written. Returns the invalid polygons per layer
    (the exact rule repairs them; the field rule skips them, but in drivable_area)."""
    invalid = {}
    map_classes = [c for c in classes if not is_box_class(c)]
    for location in sorted({s.location for s in samples}) if map_classes else []:
        expansion = dataset.map(location)
        for layer in map_classes:
            if raster_rule == "field":
                n = int((~expansion.as_defined(layer)[1]).sum())
            else:
                expansion.flat(layer)  # the polygons and their flat coordinates
                n = int(expansion.repaired.get(layer, 0))
            invalid[layer] = invalid.get(layer, 0) + n
    return invalid
