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
from laptnet_cli.errors import LaptnetError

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


def polygon_parts(geoms, labels=None, check=None) -> tuple[np.ndarray, np.ndarray]:
    """The non-empty Polygon parts of geometries (multi-parts and collections flattened), each
    with the label of the geometry it came from (default: its index).

    Invalid inputs are repaired with ``shapely.make_valid`` first, so that even-odd filling equals
    ``covers``; collapsed (zero-area) pieces such as lines and points cover no cell centre here.
    ``check`` (bool per geometry, default all): which to test for validity; map polygons, already
    validated (and repaired) once when the map was loaded, can skip the costly test.
    """
    parts = np.asarray(geoms, dtype=object).reshape(-1)
    labels = np.arange(len(parts)) if labels is None else np.asarray(labels, dtype=np.int64).reshape(-1)
    if parts.size == 0:
        return parts, labels
    check = np.ones(len(parts), dtype=bool) if check is None else np.asarray(check, dtype=bool).reshape(-1)
    invalid = np.zeros(len(parts), dtype=bool)
    invalid[check] = ~shapely.is_valid(parts[check])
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


def rasterise_layers(layers, grid: GridConfig, valid=None) -> np.ndarray:
    """Bool (C, H, W): layer c's cells whose centre is covered by any geometry of ``layers[c]``.

    All layers go through one vectorised pass (the per-call overhead is paid once per sample).
    ``valid[c]`` True: layer c's geometries are known valid (skip the validity test).
    """
    H, W = grid.H, grid.W
    layers = [np.asarray(g, dtype=object).reshape(-1) for g in layers]
    out = np.zeros((len(layers), H, W), dtype=bool)
    sizes = [len(g) for g in layers]
    if not sum(sizes):
        return out
    check = None if valid is None else np.repeat(~np.asarray(valid, dtype=bool), sizes)
    parts, part_layer = polygon_parts(np.concatenate(layers), np.repeat(np.arange(len(layers)), sizes), check)
    if parts.size == 0:
        return out
    xs, ys = cell_centres(grid)
    y0, dy = grid.ybound[0], grid.ybound[2]

    # A part whose bounding box holds no cell centre cannot cover one (exact comparisons).
    bounds = shapely.bounds(parts)
    near = (bounds[:, 2] >= xs[0]) & (bounds[:, 0] <= xs[-1]) & (bounds[:, 3] >= ys[0]) & (bounds[:, 1] <= ys[-1])
    parts, bounds, part_layer = parts[near], bounds[near], part_layer[near]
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

    # Edges wholly above the centres' y range never change a centre's parity (counted from below):
    # dropped. Edges wholly below only flip it: counted per (part, row), they become one virtual
    # crossing under the grid when odd. Only the edges in between get their crossing y computed.
    ex_lo = np.minimum(p1[:, 0], p2[:, 0])
    ex_hi = np.maximum(p1[:, 0], p2[:, 0])
    r0 = np.searchsorted(xs, ex_lo, "left")  # active rows r0 <= i < r1: ex_lo <= xs[i] < ex_hi
    r1 = np.searchsorted(xs, ex_hi, "left")
    ey_lo = np.minimum(p1[:, 1], p2[:, 1])
    ey_hi = np.maximum(p1[:, 1], p2[:, 1])
    above = ey_lo > ys[-1] + tol
    below = ey_hi < ys[0] - tol
    mid = ~(above | below)
    n_parts = len(parts)
    virtual_keys, virtual_u = [], []
    for side, at in ((below, -2.0), (above, W + 1.0)):
        if side.any():
            stride = H + 1
            diff = np.bincount(edge_part[side] * stride + r0[side], minlength=n_parts * stride)
            diff -= np.bincount(edge_part[side] * stride + r1[side], minlength=n_parts * stride)
            odd = np.flatnonzero(np.cumsum(diff).reshape(n_parts, stride)[:, :H] % 2 == 1)  # part * H + row
            virtual_keys.append(odd)
            virtual_u.append(np.full(len(odd), at))

    # Rows where a vertex sits (or a vertical edge runs) on the centre line: decided exactly.
    vx = np.concatenate([p1[mid, 0], p2[mid, 0]])
    vpart_of = np.concatenate([edge_part[mid], edge_part[mid]])
    which, vrows = _ranges(np.searchsorted(xs, vx - tol, "left"), np.searchsorted(xs, vx + tol, "right"))
    vkeys = np.unique(vpart_of[which] * H + vrows)

    # Crossings of the middle edges with the centre lines x = xs[i], half-open in x (even-odd rule).
    mid_idx = np.flatnonzero(mid)
    which, rows = _ranges(r0[mid_idx], r1[mid_idx])
    edge = mid_idx[which]
    a, b = p1[edge], p2[edge]
    ycross = a[:, 1] + (xs[rows] - a[:, 0]) * ((b[:, 1] - a[:, 1]) / (b[:, 0] - a[:, 0]))
    u = (ycross - y0) / dy - 0.5  # crossing position in units of j (cell centres at integers)
    keys = edge_part[edge] * H + rows  # (part, row) groups
    if virtual_keys:
        keys = np.concatenate([keys] + virtual_keys)
        u = np.concatenate([u] + virtual_u)
    if vkeys.size:
        keep = ~np.isin(keys, vkeys)
        keys, u = keys[keep], u[keep]
    order = np.lexsort((u, keys))
    keys, u = keys[order], u[order]
    # Each (part, row) group holds an even number of crossings; guard anyway (then decide exactly).
    if keys.size:
        gkeys, gcount = np.unique(keys, return_counts=True)
        odd = gcount % 2 == 1
        if odd.any():
            vkeys = np.union1d(vkeys, gkeys[odd])
            keep = ~np.isin(keys, gkeys[odd])
            keys, u = keys[keep], u[keep]

    flat = out.reshape(-1)
    # Fill the cells strictly inside each (sorted, paired) crossing interval, away from the band:
    # O(cells filled), no pass over the whole grid.
    ua, ub, pkey = u[0::2], u[1::2], keys[0::2]
    js = np.maximum(np.floor(ua + band) + 1, 0).astype(np.int64)
    je = np.minimum(np.ceil(ub - band) - 1, W - 1).astype(np.int64) + 1
    base = (part_layer[pkey // H] * H + pkey % H) * W
    which, cols = _ranges(js, je)
    flat[base[which] + cols] = True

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
        flat[((part_layer[part[hit]] * H + row[hit]) * W + col[hit])] = True
    return out


# --- per-sample ground truth ----------------------------------------------------------------

#: Bottom corners of a box in its own frame, in units of (length, width): x along the heading.
_BOTTOM_CORNERS = np.array([[0.5, 0.5], [-0.5, 0.5], [-0.5, -0.5], [0.5, -0.5]])


def box_footprints(translation, size, rotation, global_from_bev) -> np.ndarray:
    """(N, 4, 2) grid-frame x-y of the bottom corners of 3D boxes given in the global frame.

    ``size`` is nuScenes' ``[width, length, height]`` (length along the box's x, its heading);
    ``rotation`` (N, 4) wxyz. Float64 throughout, and the ego position is subtracted before any
    rotation, so that thousands-of-metres global coordinates cost no precision.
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
    mat = np.asarray(global_from_bev, dtype=np.float64)
    relative = np.einsum("nij,nkj->nki", rot, local) + (translation - mat[:3, 3])[:, None, :]  # global axes, ego origin
    return relative @ mat[:3, :2]  # = R^T (p - t), x-y rows only


FORMAT = "laptnet-gt"
PACKING = "packbits-msb-row-major"
META_COLUMNS = ("sample_token", "scene_token", "scene_name", "scene_description", "location", "timestamp", "split")


def _grid_patch(grid: GridConfig, global_from_bev) -> shapely.Polygon:
    """The grid's rectangle (one cell wider on each side) in global metres, for the map's STRtree query."""
    from laptnet_cli.geometry import transform_points

    x0, x1, dx = grid.xbound
    y0, y1, dy = grid.ybound
    corners = np.array([[x0 - dx, y0 - dy, 0], [x1 + dx, y0 - dy, 0], [x1 + dx, y1 + dy, 0], [x0 - dx, y1 + dy, 0]])
    return shapely.Polygon(transform_points(global_from_bev, corners)[:, :2])


def map_polygons_in_grid(map_expansion, layer: str, global_from_bev, grid: GridConfig) -> np.ndarray:
    """The polygons of ``layer`` near the ego (STRtree query), moved into the grid frame in float64."""
    candidates = map_expansion.query(layer, _grid_patch(grid, global_from_bev))
    if not candidates:
        return np.zeros(0, dtype=object)
    mat = np.asarray(global_from_bev, dtype=np.float64)  # heading only: x-y of the grid frame ignore z
    rot, origin = mat[:2, :2].copy(), mat[:2, 3].copy()
    return shapely.transform(np.asarray(candidates, dtype=object), lambda xy: (xy - origin) @ rot)  # R^T (p - t)


def sample_grids(dataset, sample, classes, grid: GridConfig, min_visibility: int = 0) -> dict:
    """The bool (H, W) ground-truth grid of every class for one sample (spec §3)."""
    from laptnet_cli.conventions import BOX_CLASSES

    global_from_bev = dataset.global_from_bev(sample.token)
    layers = []
    box_classes = [c for c in classes if c in BOX_CLASSES]
    if box_classes:
        boxes = dataset.annotations(sample.token)
        keep = np.asarray(boxes.visibility) >= min_visibility
        corners = box_footprints(boxes.translation[keep], boxes.size[keep], boxes.rotation[keep], global_from_bev)
        polys = shapely.polygons(corners) if len(corners) else np.zeros(0, dtype=object)
        categories = [c for c, k in zip(boxes.category, keep) if k]
    expansion = dataset.map(sample.location) if len(box_classes) < len(classes) else None
    for name in classes:
        if name in BOX_CLASSES:
            chosen = np.fromiter((c.startswith(BOX_CLASSES[name]) for c in categories), bool, len(categories))
            layers.append(polys[chosen])
        else:
            layers.append(map_polygons_in_grid(expansion, name, global_from_bev, grid))
    # Map polygons were validated (invalid ones repaired) when the map was loaded; boxes are checked.
    valid = [name not in BOX_CLASSES for name in classes]
    return dict(zip(classes, rasterise_layers(layers, grid, valid)))


def pack_grid(grid: np.ndarray) -> np.ndarray:
    """``numpy.packbits`` of the row-major flattened bool grid (big-endian bit order, spec §3)."""
    return np.packbits(np.asarray(grid, dtype=bool).reshape(-1))


#: popcount of every byte value, to count positive cells in packed grids without unpacking.
POPCOUNT = np.array([bin(v).count("1") for v in range(256)], dtype=np.int64)


def shard_arrays(dataset, tokens, classes, grid: GridConfig, min_visibility: int, tick=None) -> dict:
    """Metadata columns (lists / int64 array) and one packed uint8 (N, ceil(H*W/8)) array per class."""
    nbytes = (grid.H * grid.W + 7) // 8
    meta = {name: [] for name in META_COLUMNS}
    packed = {name: np.zeros((len(tokens), nbytes), dtype=np.uint8) for name in classes}
    for row, token in enumerate(tokens):
        sample = dataset.sample(token)
        for name in META_COLUMNS:
            meta[name].append(sample.token if name == "sample_token" else getattr(sample, name))
        for name, value in sample_grids(dataset, sample, classes, grid, min_visibility).items():
            packed[name][row] = pack_grid(value)
        if tick is not None:
            tick()
    meta["timestamp"] = np.asarray(meta["timestamp"], dtype=np.int64)
    return {"meta": meta, "packed": packed}


def arrow_table(arrays: dict, classes):
    """The Parquet shard's table: metadata columns, then one ``binary`` column per class (spec §3)."""
    import pyarrow as pa

    from laptnet_cli.shards import fixed_binary_column

    meta, packed = arrays["meta"], arrays["packed"]
    columns = {name: pa.array(meta[name], type=pa.int64() if name == "timestamp" else pa.string()) for name in META_COLUMNS}
    for name in classes:
        columns[name] = fixed_binary_column(packed[name])
    return pa.table(columns)


def npz_members(arrays: dict, classes) -> dict:
    """The NPZ shard's arrays: string columns as fixed-width unicode, ``timestamp`` int64, packed uint8."""
    meta, packed = arrays["meta"], arrays["packed"]
    members = {}
    for name in META_COLUMNS:
        members[name] = meta[name] if name == "timestamp" else np.asarray(meta[name], dtype=np.str_)
    for name in classes:
        members[name] = packed[name]
    return members



# --- the gen-gt run: validation, shards, workers, summary -----------------------------------

_WORKER: dict = {}


def gt_header(dataset, splits, classes, grid: GridConfig, min_visibility: int, fmt: str) -> dict:
    """The manifest's fixed keys (spec §3); also what decides whether a folder can be resumed."""
    from laptnet_cli.shards import stage_header

    return {
        **stage_header(FORMAT, dataset, splits),
        "grid": grid.to_dict(),
        "classes": list(classes),
        "min_visibility": int(min_visibility),
        "packing": PACKING,
        "shard_format": fmt,
        "columns": list(META_COLUMNS) + list(classes),
    }


def _init_worker(dataroot, version, counter, settings) -> None:
    """Worker set-up: reuse the dataset (and loaded maps) inherited through fork, else load it."""
    from laptnet_cli.runtime import worker_dataset

    dataset = worker_dataset(_WORKER.get("dataset"), dataroot, version)
    _WORKER.update(dataset=dataset, counter=counter, tick=_tick_counter, settings=settings)


def _tick_counter():
    counter = _WORKER.get("counter")
    if counter is not None:
        with counter.get_lock():
            counter.value += 1


def _write_shard(i: int) -> tuple:
    """Compute and write shard ``i``; returns (i, progress record, positive cells per class)."""
    writer, classes, grid, min_visibility, fmt = _WORKER["settings"]
    arrays = shard_arrays(_WORKER["dataset"], writer.plan[i], classes, grid, min_visibility, tick=_WORKER.get("tick"))
    if fmt == "parquet":
        record = writer.write_table(i, arrow_table(arrays, classes))
    else:
        record = writer.write_npz(i, npz_members(arrays, classes))
    positives = [int(POPCOUNT[arrays["packed"][name]].sum()) for name in classes]
    return i, record, positives


def _check_inputs(dataset, samples, classes) -> dict:
    """Fail before writing anything: LIDAR_TOP key frames, map files and layers. Returns repaired counts."""
    from laptnet_cli.conventions import BOX_CLASSES, LIDAR_CHANNEL

    for sample in samples:
        if LIDAR_CHANNEL not in sample.data:
            raise LaptnetError(f"sample {sample.token} (scene {sample.scene_name}) has no {LIDAR_CHANNEL} key frame; "
                               "the grid frame is its ego pose")
    repaired = {}
    map_classes = [c for c in classes if c not in BOX_CLASSES]
    for location in sorted({s.location for s in samples}) if map_classes else []:
        expansion = dataset.map(location)
        for layer in map_classes:
            expansion.polygons(layer)  # builds the layer and its STRtree once, before workers fork
            repaired[layer] = repaired.get(layer, 0) + int(expansion.repaired.get(layer, 0))
    return repaired


def generate_gt(
    dataroot,
    version: str,
    out,
    splits=None,
    classes=None,
    grid: GridConfig = GridConfig(),
    min_visibility: int = 0,
    fmt: str = "parquet",
    shard_size: int = 1000,
    workers: int = 1,
    shard_index: int = 0,
    num_shards: int = 1,
    overwrite: bool = False,
    progress: bool = True,
    console=None,
) -> dict:
    """Write the GT shards of every selected sample (spec §3) and, when all are done, the manifest.

    Resumable: shards finished by an earlier run with the same settings (and checksums) are kept.
    Returns a summary dict (samples, computed, kept, seconds, positive fraction per class, ...).
    """
    import time

    from rich.console import Console

    from laptnet_cli.conventions import DEFAULT_CLASSES, validate_classes
    from laptnet_cli.runtime import describe_load, load_dataset, process_pool, progress_bar, worker_context, worker_died
    from laptnet_cli.shards import ShardWriter, check_run_options, plan_shards

    console = console or Console(stderr=True)
    classes = validate_classes(DEFAULT_CLASSES if classes is None else classes)
    if fmt not in ("parquet", "npz"):
        raise LaptnetError(f"--format: expected parquet or npz, got '{fmt}'")
    if int(min_visibility) != min_visibility or min_visibility < 0:
        raise LaptnetError(f"--min-visibility: expected a whole number >= 0, got {min_visibility}")
    check_run_options(workers, shard_size, shard_index, num_shards, overwrite)
    if fmt == "parquet" and shard_size * ((grid.H * grid.W + 7) // 8) >= 2**31:
        raise LaptnetError(f"--shard-size: {shard_size} rows of a {grid.H} x {grid.W} grid exceed 2 GiB per Parquet "
                           "binary column; use a smaller --shard-size")
    start = time.perf_counter()

    dataset = load_dataset(dataroot, version, console, progress)
    samples = dataset.selected_samples(splits)
    repaired = _check_inputs(dataset, samples, classes)

    plan = plan_shards([s.token for s in samples], shard_size)
    header = gt_header(dataset, splits, classes, grid, min_visibility, fmt)
    writer = ShardWriter(out, header, ".parquet" if fmt == "parquet" else ".npz", plan, overwrite=overwrite)
    pending = writer.pending(shard_index, num_shards)
    mine = [i for i in range(len(plan)) if i % num_shards == shard_index]
    kept = [i for i in mine if i not in set(pending)]
    todo = sum(len(plan[i]) for i in pending)
    positives = np.zeros(len(classes), dtype=np.int64)
    settings = (writer, classes, grid, int(min_visibility), fmt)
    if fmt == "parquet":
        import pyarrow.parquet  # noqa: F401  (imported once, before the clock and before workers fork)

    with progress_bar("gen-gt", console, progress) as bar:
        task = bar.add_task("gen-gt", total=todo, rate="")
        t0 = time.perf_counter()

        def show(done: int) -> None:
            rate = done / max(time.perf_counter() - t0, 1e-9)
            bar.update(task, completed=done, rate=f"{rate:.0f} samples/s")

        if workers == 1 or len(pending) <= 1:
            done = [0]

            def tick():
                done[0] += 1
                if done[0] % 8 == 0 or done[0] == todo:
                    show(done[0])

            _WORKER.update(dataset=dataset, counter=None, tick=tick, settings=settings)
            try:
                for i in pending:
                    _, _, pos = _write_shard(i)
                    positives += pos
            finally:
                _WORKER.clear()
        else:
            from concurrent.futures import FIRST_COMPLETED, wait
            from concurrent.futures.process import BrokenProcessPool

            counter = worker_context().Value("q", 0)
            _WORKER["dataset"] = dataset  # inherited by forked workers (maps already loaded); spawned ones reload
            initargs = (str(dataset.dataroot), dataset.version, counter, settings)
            try:
                with process_pool(min(workers, len(pending)), _init_worker, initargs) as pool:
                    running = {pool.submit(_write_shard, i) for i in pending}
                    while running:
                        finished, running = wait(running, timeout=0.2, return_when=FIRST_COMPLETED)
                        for future in finished:
                            positives += future.result()[2]
                        show(counter.value)
            except BrokenProcessPool:
                raise LaptnetError(worker_died(writer.out_dir)) from None
            finally:
                _WORKER.clear()
        show(todo)
    manifest = writer.finalize()
    computed_rows = todo

    # Kept shards count towards the class fractions too: popcount of their packed bytes.
    if kept:
        from laptnet_cli.gt.format import shard_positives

        for i in kept:
            positives += shard_positives(writer.out_dir / writer.shard_name(i), classes, (grid.H * grid.W + 7) // 8)
    rows = sum(len(plan[i]) for i in mine)
    seconds = time.perf_counter() - start
    summary = {
        "samples": len(samples),
        "job_samples": rows,
        "computed": computed_rows,
        "kept": rows - computed_rows,
        "shards": len(plan),
        "shards_written": len(pending),
        "shards_kept": len(kept),
        "seconds": seconds,
        "load_seconds": dataset.load_seconds,
        "load": describe_load(dataset),
        "samples_per_second": computed_rows / max(time.perf_counter() - t0, 1e-9) if computed_rows else 0.0,
        "positive_fraction": {name: (float(positives[k]) / (rows * grid.H * grid.W) if rows else float("nan"))
                              for k, name in enumerate(classes)},
        "repaired_polygons": repaired,
        "manifest": str(manifest) if manifest else None,
        "out": str(writer.out_dir),
    }
    if progress:
        print_summary(summary, console)
    return summary


def print_summary(summary: dict, console) -> None:
    """Samples, shards, time, per-class positive-cell fraction, repaired polygons, manifest state."""
    from rich.table import Table

    console.print(
        f"{summary['job_samples']} of {summary['samples']} samples in this job, {summary['shards']} shard(s) in all: "
        f"{summary['shards_written']} written ({summary['computed']} samples, "
        f"{summary['samples_per_second']:.0f} samples/s), {summary['shards_kept']} kept from an earlier run; "
        f"{summary['seconds']:.1f} s in all ({summary['load']})"
    )
    table = Table(title="positive cells per class (samples of this job)")
    table.add_column("class")
    table.add_column("fraction", justify="right")
    for name, frac in summary["positive_fraction"].items():
        table.add_row(name, f"{100 * frac:.2f} %")
    console.print(table)
    if summary["repaired_polygons"]:
        repaired = summary["repaired_polygons"]
        parts = ", ".join(f"{layer}: {n}" for layer, n in repaired.items() if n) or "none"
        console.print(f"map polygons repaired with make_valid (all locations of this job): {parts}")
    if summary["manifest"]:
        console.print(f"wrote {summary['manifest']}")
    else:
        console.print(f"{summary['out']}: shards of other jobs are still missing; the last job writes manifest.json")
