"""The map's polygons as flat coordinate arrays, moved to grid frames without a shapely geometry per
sample (``MapExpansion.flat``, ``targets.map_ring_parts``): against shapely's own transform and
coordinates, and rasterised against brute force with vertices on cell centres (the exact path)."""

import numpy as np
import shapely
from shapely.geometry import Polygon, box

from laptnet_cli.conventions import GridConfig
from laptnet_cli.gt.format import unpack_grids
from laptnet_cli.gt.raster import rasterise_layers
from laptnet_cli.gt.targets import map_ring_parts
from laptnet_cli.nuscenes import MapExpansion
from test_gt_raster import brute_fast
from test_maps import MapBuilder

GRID = GridConfig()


def _frame(yaw, x, y):
    c, s = np.cos(yaw), np.sin(yaw)
    m = np.eye(4)
    m[:2, :2] = [[c, -s], [s, c]]
    m[:2, 3] = [x, y]
    return m


def _map(tmp_path, polygons):
    b = MapBuilder()
    b.add("walkway", polygons)
    b.add("drivable_area", [box(-400, -400, -390, -390)])
    return MapExpansion(b.write(tmp_path / "maps/expansion/singapore-onenorth.json"))


def _polygons(rng, snap):
    out = []
    for _ in range(7):
        c = rng.uniform(-45, 45, 2)
        ang = np.sort(rng.uniform(0, 2 * np.pi, int(rng.integers(3, 12))))
        r = rng.uniform(3, 25, len(ang))
        ring = c + np.c_[np.cos(ang) * r, np.sin(ang) * r]
        hole = c + (ring - c) * 0.3
        if snap:  # the quarter-metre lattice: vertices on cell centres and on their edges
            ring, hole = np.round(ring * 4) / 4, np.round(hole * 4) / 4
        shell = Polygon(ring)
        poly = Polygon(ring, [hole]) if shell.is_valid and shell.contains(Polygon(hole)) else shell
        if poly.is_valid:
            out.append(poly)
    return out


def test_flat_layer_equals_shapely_coordinates(tmp_path):
    m = _map(tmp_path, _polygons(np.random.default_rng(0), False))
    polygons, coords, ring_start, offsets = m.flat("walkway")
    assert list(polygons) == m.polygons("walkway")
    for k, poly in enumerate(polygons):
        mine = coords[offsets[k]:offsets[k + 1]]
        np.testing.assert_array_equal(mine, shapely.get_coordinates(poly))
        ring_sizes = [len(poly.exterior.coords)] + [len(h.coords) for h in poly.interiors]
        np.testing.assert_array_equal(np.flatnonzero(ring_start[offsets[k]:offsets[k + 1]]),
                                      np.cumsum([0] + ring_sizes[:-1]))


def test_moved_coordinates_are_the_float64_transform(tmp_path):
    """Each sample's polygons moved by R^T (p - t): bit for bit the float64 evaluation
    ``(x - tx) r00 + (y - ty) r10`` (Python floats, vertex by vertex), within a few ulps of shapely's
    transform by a matrix product; the parts' shapes (for exact decisions) carry those coordinates."""
    m = _map(tmp_path, _polygons(np.random.default_rng(1), False))
    flat = m.flat("walkway")
    frames = [_frame(0.3, 1800.25, -950.5), _frame(-2.0, 3.0, 4.0), _frame(1.0, -7.0, 2.0)]
    sample = np.array([0, 0, 0, 2, 2])
    index = np.array([0, 2, 5, 1, 2])
    none = np.zeros(0, dtype=np.int64)  # a layer without polygons near any sample: nothing from it
    parts = map_ring_parts([(flat, 0, none, none), (flat, 1, sample, index), (flat, 2, none, none)], frames,
                           n_classes=3)
    assert parts.layer.tolist() == [1, 1, 1, 7, 7]
    for b in (0, 2):
        mat = frames[b]
        (r00, r01), (r10, r11) = mat[:2, :2].tolist()
        tx, ty = mat[:2, 3].tolist()
        polygons = flat[0][index[sample == b]]
        want = np.array([[(x - tx) * r00 + (y - ty) * r10, (x - tx) * r01 + (y - ty) * r11]
                         for x, y in shapely.get_coordinates(polygons).tolist()])
        mine = np.isin(parts.part, np.flatnonzero(sample == b))
        np.testing.assert_array_equal(parts.vertices[mine], want)
        rot, origin = mat[:2, :2].copy(), mat[:2, 3].copy()
        by_matmul = shapely.transform(polygons, lambda xy, o=origin, r=rot: (xy - o) @ r)
        np.testing.assert_allclose(parts.vertices[mine], shapely.get_coordinates(by_matmul), rtol=0, atol=1e-12)
        got = parts.shapes(np.flatnonzero(sample == b))
        np.testing.assert_array_equal(shapely.get_coordinates(got), want)
        assert all(len(g.interiors) == len(p.interiors) for g, p in zip(got, polygons, strict=True))
        np.testing.assert_array_equal(parts.bounds[sample == b], shapely.bounds(got))


def test_map_ring_parts_rasterise_like_brute_force(tmp_path):
    """Identity and half-turn frames keep the lattice: vertices and edges lie on cell centres, so the
    exact path (the parts' shapes) decides rows; every layer equals brute force, parts whose box
    holds no centre (far off, between two centre rows) included."""
    rng = np.random.default_rng(2)
    # with polygons whose boxes hold no cell centre (far off; between two centre rows)
    polys = [box(200, 0, 210, 10)] + _polygons(rng, True) + [box(0.3, -5, 0.7, 5), box(-80, -80, -70, -70)]
    m = _map(tmp_path, polys)
    flat = m.flat("walkway")
    frames = [np.eye(4), _frame(np.pi, 0.0, 0.0)]
    sample = np.repeat([0, 1], len(polys))
    index = np.tile(np.arange(len(polys)), 2)
    parts = map_ring_parts([(flat, 0, sample, index)], frames, n_classes=1)
    got = rasterise_layers([(), ()], GRID, rings=parts)
    for b, mat in enumerate(frames):
        rot, origin = mat[:2, :2], mat[:2, 3]
        moved = shapely.transform(np.array(polys, dtype=object), lambda xy, o=origin, r=rot: (xy - o) @ r)
        np.testing.assert_array_equal(got[b], brute_fast(list(moved), GRID), err_msg=f"frame {b}")
    assert got.any()


def test_no_map_parts_rasterise_to_nothing(tmp_path):
    none = np.zeros(0, dtype=np.int64)
    parts = map_ring_parts([], [np.eye(4)], n_classes=2)
    assert len(parts.bounds) == 0
    flat = _map(tmp_path, [box(0, 0, 1, 1)]).flat("walkway")
    assert len(map_ring_parts([(flat, 1, none, none)], [np.eye(4)], n_classes=2).bounds) == 0
    assert not unpack_grids(np.zeros((2, (GRID.H * GRID.W + 7) // 8), np.uint8), GRID.H, GRID.W).any()
    assert not rasterise_layers([(), ()], GRID, rings=parts).any()
