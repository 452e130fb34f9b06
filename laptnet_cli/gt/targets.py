"""The ground truth of one sample (spec §3): its boxes, map polygons and map lines moved into the
grid frame in float64, then rasterised by the cell-centre rule of :mod:`laptnet_cli.gt.raster` and
the line rule of :mod:`laptnet_cli.gt.lines` (``exact``), or drawn the field's way by
:mod:`laptnet_cli.gt.field` (``field``). A class is what its definition
(:func:`laptnet_cli.conventions.class_definitions`) makes it of: box categories, or map layers
(their union)."""

from __future__ import annotations

import numpy as np
import shapely

from laptnet_cli.conventions import (
    DEFAULT_LINE_WIDTH,
    LIDAR_CHANNEL,
    MAP_LINE_LAYERS,
    GridConfig,
    category_matches,
    class_definitions,
    is_box_class,
)
from laptnet_cli.frames import global_from_grid_many
from laptnet_cli.geometry import quaternion_to_rotation, yaw_of_quaternion
from laptnet_cli.gt import field
from laptnet_cli.gt.format import unpack_grids
from laptnet_cli.gt.lines import line_cells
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


def _grid_patches(grid: GridConfig, frames, margin: float = 0.0) -> np.ndarray:
    """Per grid frame, the grid's rectangle (one cell and ``margin`` metres wider on each side) in
    global metres, for the map's STRtree query: (B,) shapely Polygons, made in one call."""
    x0, x1, dx = grid.xbound
    y0, y1, dy = grid.ybound
    dx, dy = dx + margin, dy + margin
    corners = np.array([[x0 - dx, y0 - dy], [x1 + dx, y0 - dy], [x1 + dx, y1 + dy], [x0 - dx, y1 + dy]])
    frames = np.asarray(frames, dtype=np.float64).reshape(-1, 4, 4)
    # R[:2, :2] @ corner + t for each frame (the grid's plane is z = 0): (B, 4, 2)
    moved = np.einsum("bij,kj->bki", frames[:, :2, :2], corners) + frames[:, None, :2, 3]
    return shapely.polygons(moved)


def _kept_boxes(dataset, samples, min_visibility: int) -> tuple:
    """The samples' boxes with ``visibility >= min_visibility``, in sample then annotation order:
    translation, size, rotation (arrays), the category code of each (an index into
    ``dataset.category_names()``), the number kept per sample and the visibility level of each
    (0-4, 0: an empty token)."""
    translation, size, rotation, visibility, category, counts = dataset.box_columns_many([s.token for s in samples])
    keep = visibility >= min_visibility
    kept = np.bincount(np.repeat(np.arange(len(counts)), counts)[keep], minlength=len(counts))
    return translation[keep], size[keep], rotation[keep], category[keep], kept, visibility[keep]


#: Visibility levels of a box (spec §3): 0 (an empty token), 1-4.
LEVELS = 5


def _membership(dataset, definitions: dict) -> np.ndarray:
    """Bool (categories, C): which box class (column; map classes all False) each category name of
    ``dataset.category_names()`` is in. A category may be in several classes (``vehicle`` and ``car``)."""
    names = dataset.category_names()
    out = np.zeros((len(names), len(definitions)), dtype=bool)
    for c, d in enumerate(definitions.values()):
        if d["kind"] == "box":
            out[:, c] = [category_matches(n, d["categories"]) for n in names]
    return out


def _definitions(classes, definitions) -> dict:
    """``definitions`` for ``classes`` (derived from the names when not given)."""
    if definitions is None:
        return class_definitions(classes)
    if list(definitions) != list(classes):
        raise ValueError(f"definitions for {list(definitions)}, classes {list(classes)}")
    return definitions


def sample_grids(dataset, sample, classes, grid: GridConfig, min_visibility: int = 0,
                 raster_rule: str = "exact", definitions: dict | None = None,
                 line_width: float = DEFAULT_LINE_WIDTH) -> dict:
    """The bool (H, W) ground-truth grid of every class for one sample (spec §3), by ``raster_rule``."""
    return dict(zip(classes, batch_grids(dataset, [sample], classes, grid, min_visibility, raster_rule,
                                         definitions=definitions, line_width=line_width)[0], strict=True))


def visibility_classes(classes, definitions: dict | None = None) -> list:
    """The classes that get a visibility column (spec §3): the box classes, in class order."""
    return [name for name in classes if is_box_class(name, (definitions or {}).get(name))]


def batch_grids(dataset, samples, classes, grid: GridConfig, min_visibility: int = 0,
                raster_rule: str = "exact", packed: bool = False, visibility: bool = False,
                definitions: dict | None = None, line_width: float = DEFAULT_LINE_WIDTH):
    """Bool (B, C, H, W) grids of B samples: ``[b]`` is sample b's (C, H, W); ``packed``: uint8
    (B, C, ceil(H*W/8)), each grid as ``numpy.packbits`` of it (spec §3), as gen-gt writes them.
    ``visibility``: ``(grids, vis)`` with vis uint8 (B, V, H, W) for the V classes of
    :func:`visibility_classes`: per cell the highest visibility level of the boxes that set it, 0
    where none (spec §3), by the same rule as the grid.

    ``definitions``: what each class is made of (:func:`laptnet_cli.conventions.class_definitions`;
    derived from the class names when None). Exact rule: the polygons of all the samples go
    through one :func:`rasterise_layers_packed` call (its fixed per-call cost, most of it for a
    single sample, is paid once per batch; cells do not depend on the batch), the lines through
    one :func:`laptnet_cli.gt.lines.line_cells` call, ORed into their classes. Each box is
    rasterised once per class it is in, into the layer of that class and its visibility level; a
    box class's grid is the OR of its levels' (the same cells: a cell is set iff some box covers
    its centre), its visibility the highest level set.
    """
    B, C = len(samples), len(classes)
    H, W = grid.H, grid.W
    definitions = _definitions(classes, definitions)
    vis_names = visibility_classes(classes, definitions)
    if raster_rule == "field":
        made = [field_sample_grids(dataset, s, classes, grid, min_visibility, definitions, visibility=True)
                for s in samples]
        grids = np.stack([np.stack([g[name] for name in classes]) for g, _ in made]).reshape(B, C, H, W)
        vis = np.stack([np.stack([v[name] for name in vis_names]) if vis_names else np.zeros((0, H, W), np.uint8)
                        for _, v in made]).reshape(B, len(vis_names), H, W)
        out = np.packbits(grids.reshape(B, C, -1), axis=2) if packed else grids
        return (out, vis) if visibility else out
    frames = global_from_grid_many(dataset, [s.token for s in samples])  # (B, 4, 4)
    n_layers = C + LEVELS * len(vis_names)  # layers per sample: the classes, then (box class, level)
    quads, rings = _batch_inputs(dataset, samples, definitions, grid, min_visibility, frames, n_layers)
    out = rasterise_layers_packed([()] * (B * n_layers), grid, None, quads, rings)  # (B * n_layers, nbytes)
    lines = _batch_lines(dataset, samples, definitions, grid, frames, line_width, n_layers)
    if lines is not None:
        layers, cells = lines
        out[layers] |= np.packbits(cells, axis=1)
    out = out.reshape(B, n_layers, -1)
    levels = out[:, C:].reshape(B, len(vis_names), LEVELS, out.shape[-1])  # (B, V, levels, nbytes)
    columns = [c for c, name in enumerate(classes) if name in vis_names]
    out = out[:, :C]
    out[:, columns] = np.bitwise_or.reduce(levels, axis=2)
    vis = None
    if visibility and not vis_names:  # only map classes: no visibility column
        vis = np.zeros((B, 0, H, W), dtype=np.uint8)
    elif visibility:
        bits = unpack_grids(levels.reshape(-1, levels.shape[-1]), H, W).reshape(B, len(vis_names), LEVELS, H, W)
        vis = (bits * np.arange(LEVELS, dtype=np.uint8)[:, None, None]).max(axis=2).astype(np.uint8)  # (B, V, H, W)
    if not packed:
        out = unpack_grids(out.reshape(B * C, -1), H, W).reshape(B, C, H, W)
    return (out, vis) if visibility else out


def _by_location(samples) -> dict:
    """Sample positions per location, in first-seen order."""
    by_location: dict[str, list[int]] = {}
    for b, sample in enumerate(samples):
        by_location.setdefault(sample.location, []).append(b)
    return by_location


def _map_parts(definitions: dict, line: bool) -> list:
    """``(class index, layer)`` of the map classes' polygon layers (``line`` False) or line layers."""
    return [(c, layer) for c, d in enumerate(definitions.values()) if d["kind"] == "map"
            for layer in d["layers"] if (layer in MAP_LINE_LAYERS) == line]


def _batch_inputs(dataset, samples, definitions: dict, grid: GridConfig, min_visibility: int, frames,
                  n_layers: int) -> tuple:
    """The batch's box footprints (corner arrays, and the layer ``sample * n_layers + C + LEVELS *
    v + level`` of each: box class v of :func:`visibility_classes`, at the box's visibility level)
    and its map polygons (layer ``sample * n_layers + class``) as one :class:`RingParts`, grid
    frame. Batched where the result per sample cannot change: one footprint computation for all
    boxes, one STRtree query per layer and location. A box in several classes (``vehicle`` and
    ``car``) is a quad of each."""
    n_classes = len(definitions)
    quads = (np.zeros((0, 4, 2)), np.zeros(0, dtype=np.int64))
    box_columns = [c for c, d in enumerate(definitions.values()) if d["kind"] == "box"]
    if box_columns:
        translation, size, rotation, category, counts, level = _kept_boxes(dataset, samples, min_visibility)
        member = _membership(dataset, definitions)[category][:, box_columns]  # (N, V)
        wanted = member.any(axis=1)
        sample = np.repeat(np.arange(len(samples)), counts)[wanted]
        # corner arrays for the rasteriser (no shapely for them), only of the boxes wanted
        corners = box_footprints(translation[wanted], size[wanted], rotation[wanted], frames,
                                 np.bincount(sample, minlength=len(samples)))
        box, v = np.nonzero(member[wanted])  # (box, box class) pairs, box-major
        quads = (corners[box], sample[box] * n_layers + n_classes + LEVELS * v + level[wanted][box])
    parts = _map_parts(definitions, line=False)
    found = []  # (flat layer, class, sample per candidate, polygon index per candidate)
    if parts:
        patches = _grid_patches(grid, frames)
        for location, members in _by_location(samples).items():
            expansion = dataset.map(location)
            for c, layer in parts:
                which, index = expansion.query_index_many(layer, patches[members])
                found.append((expansion.flat(layer), c, np.asarray(members)[which], index))
    return quads, map_ring_parts(found, frames, n_layers)


def _batch_lines(dataset, samples, definitions: dict, grid: GridConfig, frames, line_width: float, n_layers: int):
    """``(layers, cells)``: the flat layers ``sample * n_layers + class`` that line layers feed and their
    bool (n, H * W) cells within ``line_width / 2`` of a line (None without line classes). Each
    line moved into its sample's grid frame (float64, as the polygons), whole (not clipped)."""
    parts = _map_parts(definitions, line=True)
    if not parts:
        return None
    patches = _grid_patches(grid, frames, margin=0.5 * line_width)
    vertices, label, layer = [], [], []
    n_lines = 0
    for location, members in _by_location(samples).items():
        expansion = dataset.map(location)
        for c, name in parts:
            lines, coords, offsets, tree = expansion.flat_lines(name)
            which, index = tree.query(patches[members], predicate="intersects")
            if not len(index):
                continue
            sample = np.asarray(members)[which]
            lo, hi = offsets[index], offsets[index + 1]
            count = hi - lo
            vertices.append(_moved_coords(coords[flat_ranges(lo, hi)], frames, np.repeat(sample, count)))
            label.append(np.repeat(np.arange(n_lines, n_lines + len(index)), count))
            layer.append(np.repeat(sample * n_layers + c, count))
            n_lines += len(index)
    wanted = np.unique(np.concatenate(layer)) if layer else np.zeros(0, dtype=np.int64)
    if not len(wanted):
        return wanted, np.zeros((0, grid.H * grid.W), dtype=bool)
    compact = np.searchsorted(wanted, np.concatenate(layer))
    return wanted, line_cells(np.concatenate(vertices), np.concatenate(label), compact, len(wanted), grid, line_width)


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
                       definitions: dict | None = None, visibility: bool = False):
    """The field rule's grids of one sample (:mod:`laptnet_cli.gt.field`): boxes in the ego frame of the
    LIDAR_TOP pose with its full rotation, map layers in the patch of its position and heading; a
    union of layers is the OR of their masks (as BEVFusion ORs the devkit's).
    ``visibility``: ``(grids, {box class: uint8 (H, W)})``, the levels by :func:`field.box_visibility`."""
    definitions = _definitions(classes, definitions)
    lidar = dataset.channel_data(sample.token, LIDAR_CHANNEL)
    out, vis = {}, {}
    if any(d["kind"] == "box" for d in definitions.values()):
        translation, size, rotation, category, _, level = _kept_boxes(dataset, [sample], min_visibility)
        member = _membership(dataset, definitions)[category]
        corners = box_footprints(translation, size, rotation, lidar.global_from_ego())
    yaw = float(yaw_of_quaternion(lidar.ego_rotation))
    ego_xy = lidar.ego_translation[:2]
    patch = field.patch_polygon(*field.patch_of(ego_xy, yaw, grid))
    expansion = None
    for c, (name, d) in enumerate(definitions.items()):
        if d["kind"] == "box":
            mine = member[:, c]
            out[name] = field.box_grid(corners[mine], grid)
            if visibility:
                vis[name] = field.box_visibility(corners[mine], level[mine], grid)
            continue
        expansion = expansion or dataset.map(sample.location)
        grid_c = np.zeros((grid.H, grid.W), dtype=bool)
        for layer in d["layers"]:
            if layer in MAP_LINE_LAYERS:
                lines, _, _, tree = expansion.flat_lines(layer)
                grid_c |= field.line_grid(lines[tree.query(patch)], ego_xy, yaw, grid)
                continue
            # What the devkit iterates over: the whole layer in record order, the invalid polygons
            # skipped except in drivable_area; the STRtree only drops those that cannot meet the patch.
            polygons, valid, tree = expansion.as_defined(layer)
            index = np.sort(tree.query(patch))
            if layer != "drivable_area":
                index = index[valid[index]]
            grid_c |= field.map_grid(polygons[index], ego_xy, yaw, grid)
        out[name] = grid_c
    return (out, vis) if visibility else out


def map_layers_of(definitions: dict) -> list:
    """The map layers that the classes are made of, each once, in class order."""
    return list(dict.fromkeys(layer for d in definitions.values() if d["kind"] == "map" for layer in d["layers"]))


def prepare_map_layers(dataset, samples, definitions: dict, raster_rule: str = "exact") -> tuple:
    """Load every map layer the samples need (and its STRtree) once, before workers fork; map files
    and layers are checked here, before anything is written. Returns the invalid polygons per
    polygon layer (the exact rule repairs them; the field rule skips them, but in drivable_area)
    and the records per layer summed over the samples' maps (0: a class made of it is empty)."""
    if not isinstance(definitions, dict):
        definitions = class_definitions(definitions)
    invalid, records = {}, {}
    layers = map_layers_of(definitions)
    for location in sorted({s.location for s in samples}) if layers else []:
        expansion = dataset.map(location)
        for layer in layers:
            records[layer] = records.get(layer, 0) + expansion.record_count(layer)
            if layer in MAP_LINE_LAYERS:
                expansion.flat_lines(layer)
                continue
            if raster_rule == "field":
                n = int((~expansion.as_defined(layer)[1]).sum())
            else:
                expansion.flat(layer)  # the polygons and their flat coordinates
                n = int(expansion.repaired.get(layer, 0))
            invalid[layer] = invalid.get(layer, 0) + n
    return invalid, records
