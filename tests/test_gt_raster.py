"""The GT rasteriser against brute force (shapely ``covers`` on every cell centre) and hand-worked cases."""

import numpy as np
import pytest
import shapely
from pyquaternion import Quaternion

from laptnet_cli.conventions import GridConfig
from laptnet_cli.gt.raster import rasterise
from laptnet_cli.gt.targets import box_footprints
from oracles import require

DEFAULT = GridConfig()


def brute(geoms, grid):
    """Slow, obvious reference: one shapely Point per cell centre, ``covers`` by each polygon."""
    x0, _, dx = grid.xbound
    y0, _, dy = grid.ybound
    out = np.zeros((grid.H, grid.W), dtype=bool)
    for i in range(grid.H):
        for j in range(grid.W):
            pt = shapely.Point(x0 + (i + 0.5) * dx, y0 + (j + 0.5) * dy)
            out[i, j] = any(g.covers(pt) for g in geoms)
    return out


def brute_fast(geoms, grid):
    """The same reference, with shapely's array form of ``covers`` (used for the many random cases)."""
    x0, _, dx = grid.xbound
    y0, _, dy = grid.ybound
    xs = x0 + (np.arange(grid.H) + 0.5) * dx
    ys = y0 + (np.arange(grid.W) + 0.5) * dy
    pts = shapely.points(*np.meshgrid(xs, ys, indexing="ij"))
    out = np.zeros((grid.H, grid.W), dtype=bool)
    for g in geoms:
        out |= shapely.covers(g, pts)
    return out


def block(i0, i1, j0, j1, grid=DEFAULT):
    out = np.zeros((grid.H, grid.W), dtype=bool)
    out[i0:i1, j0:j1] = True
    return out


# Default grid: centre of cell i is x = -49.75 + 0.5 i, so x = 0.25 is i = 100, x = 0.75 is i = 101, ...


def test_axis_aligned_box_covers_known_block():
    box = shapely.box(0.0, -1.0, 2.0, 1.0)  # centres 0.25..1.75 -> i 100..103; -0.75..0.75 -> j 98..101
    np.testing.assert_array_equal(rasterise([box], DEFAULT), block(100, 104, 98, 102))


def test_box_edges_through_centres_are_included():
    box = shapely.box(0.25, -0.75, 1.75, 0.75)  # every edge passes through a row/column of centres
    np.testing.assert_array_equal(rasterise([box], DEFAULT), block(100, 104, 98, 102))
    thin = shapely.box(0.25, -0.75, 0.25 + 1e-9, 0.75)  # a sliver on the centre line x = 0.25
    np.testing.assert_array_equal(rasterise([thin], DEFAULT), block(100, 101, 98, 102))


def test_box_at_45_degrees_from_footprints():
    # 2 m x 2 m box at yaw 45 deg centred on the centre of cell (100, 100): a diamond |dx|+|dy| <= sqrt(2),
    # so the cells at offsets (a, b) with 0.5 (|a| + |b|) <= 1.414 are set: |a| + |b| <= 2, 13 cells.
    corners = box_footprints([[0.25, 0.25, 0.0]], [[2.0, 2.0, 1.5]], [Quaternion(axis=[0, 0, 1], degrees=45).elements],
                             np.eye(4))
    expect = np.zeros((200, 200), dtype=bool)
    for a in range(-2, 3):
        for b in range(-2, 3):
            if abs(a) + abs(b) <= 2:
                expect[100 + a, 100 + b] = True
    got = rasterise(shapely.polygons(corners), DEFAULT)
    assert got.sum() == 13
    np.testing.assert_array_equal(got, expect)


def test_diamond_with_vertices_on_centres():
    diamond = shapely.Polygon([(0.75, 0.25), (0.25, 0.75), (-0.25, 0.25), (0.25, -0.25)])
    expect = np.zeros((200, 200), dtype=bool)
    expect[[100, 101, 100, 99, 100], [100, 100, 101, 100, 99]] = True
    np.testing.assert_array_equal(rasterise([diamond], DEFAULT), expect)


def test_centre_exactly_on_oblique_edge():
    # The hypotenuse from (1.25, 0.25) to (0.25, 1.25) runs through the centre (0.75, 0.75) of cell (101, 101).
    tri = shapely.Polygon([(0.25, 0.25), (1.25, 0.25), (0.25, 1.25)])
    expect = np.zeros((200, 200), dtype=bool)
    expect[[100, 101, 102, 100, 101, 100], [100, 100, 100, 101, 101, 102]] = True
    np.testing.assert_array_equal(rasterise([tri], DEFAULT), expect)


def test_box_half_outside_the_grid():
    box = shapely.box(49.0, -0.4, 52.0, 0.4)  # x centres 49.25, 49.75 -> i 198, 199; y -0.25, 0.25 -> j 99, 100
    np.testing.assert_array_equal(rasterise([box], DEFAULT), block(198, 200, 99, 101))
    assert not rasterise([shapely.box(50.0, 0.0, 60.0, 5.0)], DEFAULT).any()  # touches x = 50: no centre there
    assert not rasterise([], DEFAULT).any()


def test_polygon_with_hole_edges_on_centres():
    # Square [-5, 5]^2 (centres -4.75..4.75: i, j in 90..109) minus the open hole (-1.75, 1.75)^2: the hole's
    # edge runs through centres, which stay set; the 6 x 6 centres strictly inside (-1.25..1.25) are cleared.
    poly = shapely.Polygon(shapely.box(-5, -5, 5, 5).exterior.coords,
                           [shapely.box(-1.75, -1.75, 1.75, 1.75).exterior.coords])
    expect = block(90, 110, 90, 110)
    expect[97:103, 97:103] = False
    got = rasterise([poly], DEFAULT)
    assert got.sum() == 400 - 36
    np.testing.assert_array_equal(got, expect)


def test_small_grid_against_pointwise_brute_force():
    grid = GridConfig((-4.0, 4.0, 0.5), (-3.0, 3.0, 0.25))
    shapes = [
        shapely.Polygon([(-3.75, -2.875), (2.25, -1.125), (0.25, 2.875)],
                        [[(-0.25, -0.625), (0.75, -0.625), (0.25, 0.375)]]),
        shapely.box(1.25, 0.125, 3.75, 2.625),
    ]
    np.testing.assert_array_equal(rasterise(shapes, grid), brute(shapes, grid))


def _random_polygon(rng, snap):
    c = rng.uniform(-60, 60, 2)
    n = int(rng.integers(3, 14))
    ang = np.sort(rng.uniform(0, 2 * np.pi, n))
    r = rng.uniform(0.5, 30, n)
    ring = c + np.c_[np.cos(ang) * r, np.sin(ang) * r]
    hole = c + np.c_[np.cos(ang) * r, np.sin(ang) * r] * rng.uniform(0.2, 0.6)
    if snap:  # vertices on the quarter-metre lattice: centres land on vertices, vertical edges, oblique edges
        ring, hole = np.round(ring * 4) / 4, np.round(hole * 4) / 4
    shell = shapely.Polygon(ring)
    hole_poly = shapely.Polygon(hole)
    if rng.random() < 0.6 and shell.is_valid and hole_poly.is_valid and shell.contains(hole_poly):
        return shapely.Polygon(ring, [hole])
    return shell


@pytest.mark.parametrize("snap", [False, True])
def test_random_polygons_with_holes_equal_brute_force(snap):
    rng = np.random.default_rng(1234 + snap)
    grids = [DEFAULT, GridConfig((-30.0, 45.0, 0.3), (-20.0, 40.0, 0.25))]
    checked_holes = 0
    for case in range(60):
        grid = grids[case % 2]
        geoms = [_random_polygon(rng, snap) for _ in range(int(rng.integers(1, 5)))]
        checked_holes += sum(len(g.interiors) for g in geoms)
        reference = brute_fast([shapely.make_valid(g) for g in geoms], grid)
        np.testing.assert_array_equal(rasterise(geoms, grid), reference, err_msg=f"case {case}")
    assert checked_holes > 10


def test_random_boxes_equal_brute_force():
    rng = np.random.default_rng(7)
    # A far-away ego (thousands of metres) at a random heading: the boxes go through the global frame.
    for case in range(30):
        yaw = rng.uniform(-np.pi, np.pi)
        ego = np.array([1800.0, 900.0, 0.0]) + rng.uniform(-100, 100, 3)
        q_ego = Quaternion(axis=[0, 0, 1], angle=yaw)
        global_from_grid = q_ego.transformation_matrix
        global_from_grid[:3, 3] = ego
        n = int(rng.integers(1, 40))
        local = np.c_[rng.uniform(-55, 55, (n, 2)), rng.uniform(-1, 1, n)]
        centres = local @ global_from_grid[:3, :3].T + ego
        sizes = np.c_[rng.uniform(0.3, 3, n), rng.uniform(0.3, 12, n), rng.uniform(0.5, 4, n)]
        rots = np.array([Quaternion(axis=[0, 0, 1], angle=a).elements for a in rng.uniform(-np.pi, np.pi, n)])
        corners = box_footprints(centres, sizes, rots, global_from_grid)
        polys = list(shapely.polygons(corners))
        np.testing.assert_array_equal(rasterise(polys, DEFAULT), brute_fast(polys, DEFAULT), err_msg=f"case {case}")


@pytest.mark.oracle
def test_box_footprints_match_devkit_box_with_pitch_and_roll():
    data_classes = require("nuscenes.utils.data_classes")

    rng = np.random.default_rng(3)
    ego_q = Quaternion(axis=[0.1, -0.05, 1.0], angle=0.7)
    ego_t = np.array([1234.5, 2345.6, 0.3])
    global_from_grid = np.r_[np.c_[ego_q.rotation_matrix, ego_t], [[0, 0, 0, 1]]]
    centres = ego_t + rng.uniform(-40, 40, (10, 3))
    sizes = rng.uniform(0.5, 6, (10, 3))
    quats = [Quaternion(axis=rng.normal(size=3), angle=rng.uniform(-3, 3)) for _ in range(10)]
    got = box_footprints(centres, sizes, np.array([q.elements for q in quats]), global_from_grid)
    for k in range(10):
        box = data_classes.Box(centres[k], sizes[k], quats[k])
        box.translate(-ego_t)
        box.rotate(ego_q.inverse)
        expect = box.bottom_corners()[:2].T  # devkit order: (+l,-w), (+l,+w), (-l,+w), (-l,-w)
        np.testing.assert_allclose(got[k][[3, 0, 1, 2]], expect, atol=1e-9, rtol=0)
        assert shapely.Polygon(got[k]).is_valid


def test_multipolygon_and_invalid_polygon_are_handled():
    bowtie = shapely.Polygon([(0, 0), (10, 10), (10, 0), (0, 10)])  # self-intersecting: repaired
    multi = shapely.MultiPolygon([shapely.box(-20, -20, -10, -15), shapely.box(20.25, 20.25, 30, 21)])
    geoms = [bowtie, multi]
    np.testing.assert_array_equal(rasterise(geoms, DEFAULT),
                                  brute_fast([shapely.make_valid(g) for g in geoms], DEFAULT))


def test_layers_in_one_pass_equal_separate_brute_force():
    from laptnet_cli.gt.raster import rasterise_layers

    rng = np.random.default_rng(99)
    layers = [[_random_polygon(rng, snap=bool(k % 2)) for _ in range(int(rng.integers(0, 4)))] for k in range(5)]
    layers[2] = []  # an empty layer stays empty
    got = rasterise_layers(layers, DEFAULT)
    assert got.shape == (5, 200, 200)
    for k, geoms in enumerate(layers):
        np.testing.assert_array_equal(got[k], brute_fast([shapely.make_valid(g) for g in geoms], DEFAULT),
                                      err_msg=f"layer {k}")
    assert not got[2].any() and got.any()


def test_convex_quads_by_hand():
    from laptnet_cli.gt.raster import convex_quads

    square = [[0, 0], [1, 0], [1, 1], [0, 1]]
    clockwise = square[::-1]
    bow_tie = [[0, 0], [1, 1], [1, 0], [0, 1]]
    flat = [[0, 0], [1, 0], [2, 0], [1, 0]]  # zero area
    point = [[5, 5]] * 4
    needle = [[0, 0], [10, 0], [10, 1e-14], [0, 1e-14]]  # thinner than the rounding of its coordinates' bound
    far_box = [[1800.0, 900.0], [1804.5, 900.0], [1804.5, 902.0], [1800.0, 902.0]]
    got = convex_quads(np.array([square, clockwise, bow_tie, flat, point, needle, far_box], dtype=np.float64))
    np.testing.assert_array_equal(got, [True, True, False, False, False, False, True])


def test_box_quads_equal_the_shapely_path_and_brute_force():
    """Footprints given as corner arrays (no shapely, see rasterise_layers) rasterise like the same
    footprints as shapely polygons, degenerate ones included (those take the shapely path)."""
    from laptnet_cli.gt.raster import rasterise_layers

    rng = np.random.default_rng(21)
    for case in range(20):
        yaw = rng.uniform(-np.pi, np.pi)
        ego = np.array([1800.0, 900.0, 0.0]) + rng.uniform(-100, 100, 3)
        global_from_grid = Quaternion(axis=[0, 0, 1], angle=yaw).transformation_matrix
        global_from_grid[:3, 3] = ego
        n = int(rng.integers(1, 60))
        local = np.c_[rng.uniform(-55, 55, (n, 2)), rng.uniform(-1, 1, n)]
        local[: n // 4, :2] = np.round(local[: n // 4, :2] * 4) / 4  # centres and edges on cell borders/centres
        sizes = np.c_[rng.uniform(0.3, 3, n), rng.uniform(0.3, 12, n), rng.uniform(0.5, 4, n)]
        sizes[rng.random(n) < 0.1, :2] = 0.0  # degenerate: a point
        sizes[rng.random(n) < 0.1, 0] = 0.0  # degenerate: a segment
        rots = np.array([Quaternion(axis=[0, 0, 1], angle=a).elements
                         for a in rng.choice([0.0, np.pi / 2, np.pi / 4, *rng.uniform(-np.pi, np.pi, 3)], n)])
        corners = box_footprints(local @ global_from_grid[:3, :3].T + ego, sizes, rots, global_from_grid)
        split = int(rng.integers(0, n + 1))  # two layers: boxes in both forms side by side
        got = rasterise_layers([[], list(shapely.polygons(corners[split:]))], DEFAULT, quads=[corners[:split],
                                                                                              np.zeros((0, 4, 2))])
        polys = list(shapely.polygons(corners))
        want = rasterise(polys, DEFAULT)
        np.testing.assert_array_equal(got[0] | got[1], want, err_msg=f"case {case}")
        np.testing.assert_array_equal(got[0], rasterise(polys[:split], DEFAULT), err_msg=f"case {case}")
        np.testing.assert_array_equal(want, brute_fast(polys, DEFAULT), err_msg=f"case {case}")


def test_box_footprints_of_several_samples_equal_each_sample_alone_bit_for_bit():
    """gen-gt computes the footprints of a batch's boxes at once (``counts`` per sample, a frame
    each): every corner equals the one-sample call's, to the bit, whatever the batch around it."""
    from laptnet_cli.geometry import quaternion_from_yaw, rigid_transform

    rng = np.random.default_rng(11)
    counts = [0, 1, 5, 0, 37, 2, 78]
    frames = [rigid_transform(quaternion_from_yaw(rng.uniform(-np.pi, np.pi)), rng.uniform(-2000, 2000, 3))
              for _ in counts]
    n = sum(counts)
    translation = np.repeat([f[:3, 3] for f in frames], counts, axis=0) + rng.normal(size=(n, 3)) * 30
    size = rng.uniform(0.3, 12, (n, 3))
    rotation = rng.normal(size=(n, 4))
    together = box_footprints(translation, size, rotation, frames, counts)
    start = 0
    for frame, count in zip(frames, counts, strict=True):
        alone = box_footprints(translation[start:start + count], size[start:start + count],
                               rotation[start:start + count], frame)
        assert alone.tobytes() == together[start:start + count].tobytes()
        start += count
    assert box_footprints(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0, 4)), frames[:2], [0, 0]).shape == (0, 4, 2)


def testflat_ranges_concatenate_the_ranges():
    from laptnet_cli.gt.raster import flat_ranges

    rng = np.random.default_rng(2)
    lo = rng.integers(-50, 1000, 300)
    hi = lo + rng.integers(-5, 40, 300)  # some empty or reversed: nothing from those
    expected = np.concatenate([np.arange(a, b) for a, b in zip(lo, hi, strict=True)] + [np.zeros(0, np.int64)])
    np.testing.assert_array_equal(flat_ranges(lo, hi), expected)
    assert flat_ranges(np.zeros(0, np.int64), np.zeros(0, np.int64)).size == 0


def test_sorted_groups_equal_lexsort():
    """Ordered by key; groups of more than two by u as well (lexsort's order); pairs hold the same
    two values as lexsort's, in either order."""
    from laptnet_cli.gt.raster import _sorted_groups

    rng = np.random.default_rng(4)
    many_sizes = np.repeat(np.arange(40), np.arange(3, 43))  # 40 distinct group sizes: the lexsort path
    for n, n_keys in ((0, 1), (1, 1), (2, 1), (500, 40), (3000, 1500), (3000, 3), (len(many_sizes), 0)):
        keys = rng.integers(0, n_keys, n) if n_keys else rng.permutation(many_sizes)
        u = rng.choice([rng.uniform(-2, 300), 1.5, -2.0], n) if n else np.zeros(0)  # ties included
        order = np.lexsort((u, keys))
        got_keys, got_u, starts, count = _sorted_groups(keys.copy(), u.copy())
        np.testing.assert_array_equal(got_keys, keys[order])
        distinct, _, size = np.unique(keys, return_index=True, return_counts=True)
        np.testing.assert_array_equal(got_keys[starts], distinct)
        np.testing.assert_array_equal(count, size)
        want = u[order]
        for start, c in zip(starts, count, strict=True):
            mine, theirs = got_u[start:start + c], want[start:start + c]
            np.testing.assert_array_equal(np.sort(mine) if c == 2 else mine, theirs)


def test_unique_equals_numpy_unique():
    from laptnet_cli.gt.raster import _unique

    rng = np.random.default_rng(5)
    for n in (0, 1, 7, 5000):
        a = rng.integers(-20, 300, n)
        np.testing.assert_array_equal(_unique(a.copy()), np.unique(a))


def test_vertices_one_ulp_off_centre_lines_equal_brute_force():
    """Vertices and vertical edges a float64 step beside a centre line (either side), quads and shapely
    parts: the rows near them go to the exact test; the result is the brute force's."""
    from laptnet_cli.gt.raster import rasterise_layers

    x = 0.25  # the centre line of row 100
    shapes, quads = [], []
    for k, side in enumerate((-np.inf, np.inf)):
        xv = np.nextafter(x, side)
        y = -20.0 + 12 * k
        shapes.append(shapely.Polygon([(xv, y), (xv + 3.1, y - 2.3), (xv + 5.0, y + 4.7), (xv, y + 6.0)]))
        shapes.append(shapely.Polygon([(xv - 4.0, y + 1.1), (xv, y + 3.25), (xv + 2.2, y + 2.0), (xv - 1.3, y - 1.7)]))
        quads.append([[xv, 20.0 + k], [xv + 2.0, 20.0 + k], [xv + 2.0, 23.75 + k], [xv, 23.75 + k]])
    got = rasterise_layers([shapes, []], DEFAULT, quads=[np.zeros((0, 4, 2)), np.array(quads)])
    np.testing.assert_array_equal(got[0], brute_fast(shapes, DEFAULT))
    np.testing.assert_array_equal(got[1], brute_fast(list(shapely.polygons(np.array(quads))), DEFAULT))
    assert got[0].any() and got[1].any()


def test_rasterising_does_not_import_numpy_ma():
    """np.unique (numpy 2) imports numpy.ma on its first call, ~20 ms inside gen-gt's first batch: the
    rasteriser and the map's ring parts avoid it, even where cells are decided exactly."""
    import subprocess
    import sys

    code = (
        "import sys, shapely\n"
        "from laptnet_cli.conventions import GridConfig\n"
        "from laptnet_cli.gt.raster import rasterise\n"
        "import numpy as np\n"
        "from laptnet_cli.gt.raster import rasterise_layers_packed\n"
        "from laptnet_cli.gt.targets import map_ring_parts\n"
        "g = rasterise([shapely.box(0.25, -0.75, 1.75, 0.75), shapely.Point(3, 3).buffer(2)], GridConfig())\n"
        "assert g.sum() > 0\n"
        "polys = np.array([shapely.box(0.25, -0.75, 1.75, 0.75), shapely.box(5, 5, 9, 9)], dtype=object)\n"
        "coords = shapely.get_coordinates(polys)\n"
        "flat = (polys, coords, np.arange(len(coords)) % 5 == 0, np.array([0, 5, 10]))\n"
        "parts = map_ring_parts([(flat, 0, np.array([0, 0, 1]), np.array([0, 1, 1]))], [np.eye(4)] * 2, 1)\n"
        "assert rasterise_layers_packed([(), ()], GridConfig(), rings=parts).any()\n"
        "print('numpy.ma' in sys.modules)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


def test_set_bit_ranges_equal_packbits_of_the_filled_cells():
    """Ranges within one byte, across bytes, sharing bytes, overlapping, empty, reversed: the bits
    equal numpy.packbits of a bool array filled range by range."""
    from laptnet_cli.gt.raster import _set_bit_ranges, _set_bits

    rng = np.random.default_rng(6)
    n_bits = 8 * 97
    for n in (0, 1, 40, 600):
        lo = rng.integers(0, n_bits, n)
        hi = np.minimum(lo + rng.choice([0, 1, 3, 7, 8, 9, 30], n) - rng.choice([0, 0, 0, 2], n), n_bits)
        bits = rng.integers(0, n_bits, n // 3)
        want = np.zeros(n_bits, dtype=bool)
        for a, b in zip(lo, hi, strict=True):
            want[a:b] = True
        want[bits] = True
        buf = np.zeros(n_bits // 8, dtype=np.uint8)
        _set_bit_ranges(buf, lo, hi)
        _set_bits(buf, bits)
        np.testing.assert_array_equal(buf, np.packbits(want))


def test_packed_layers_on_a_grid_whose_rows_are_not_whole_bytes():
    """W = 101 (rows straddle bytes, the last byte padded): packed output = packbits of the brute
    force, padding bits 0."""
    from laptnet_cli.gt.raster import rasterise_layers_packed

    grid = GridConfig((-20.0, 21.1, 0.3), (-15.0, 15.3, 0.3))
    assert grid.W % 8 and (grid.H * grid.W) % 8
    rng = np.random.default_rng(8)
    geoms = [_random_polygon(rng, snap) for snap in (False, True) for _ in range(6)]
    quads = [[[-3.0, -2.0], [4.1, -2.5], [4.6, 3.3], [-2.2, 2.9]]]
    got = rasterise_layers_packed([geoms[:6], geoms[6:]], grid, quads=[np.array(quads), np.zeros((0, 4, 2))])
    ref0 = brute_fast([shapely.make_valid(g) for g in geoms[:6]] + list(shapely.polygons(np.array(quads))), grid)
    ref1 = brute_fast([shapely.make_valid(g) for g in geoms[6:]], grid)
    np.testing.assert_array_equal(got, np.stack([np.packbits(ref0.reshape(-1)), np.packbits(ref1.reshape(-1))]))


def test_rank_equals_searchsorted():
    """The arithmetic rank of the row centres equals searchsorted: random values, the centres
    themselves and their float64 neighbours, values far outside, infinities, NaN."""
    from laptnet_cli.gt.raster import _rank

    rng = np.random.default_rng(9)
    for grid in (DEFAULT, GridConfig((-30.0, 45.0, 0.3), (-20.0, 40.0, 0.25)), GridConfig((-1e4, 1e4, 0.1), (0, 1, 1))):
        xs, _ = grid.cell_centres()
        v = np.concatenate([rng.uniform(xs[0] - 5, xs[-1] + 5, 3000), xs, np.nextafter(xs, np.inf),
                            np.nextafter(xs, -np.inf), [-1e300, 1e300, np.inf, -np.inf, np.nan, 0.0, -0.0]])
        np.testing.assert_array_equal(_rank(xs, v, grid.xbound[0], grid.xbound[2]), np.searchsorted(xs, v, "left"))


def test_compact_equals_unique_with_inverse():
    from laptnet_cli.gt.raster import _compact

    rng = np.random.default_rng(10)
    for n in (0, 1, 50, 4000):
        ids = rng.integers(0, 700, n)
        got, inverse = _compact(ids, 700)
        want, want_inverse = np.unique(ids, return_inverse=True)
        np.testing.assert_array_equal(got, want)
        np.testing.assert_array_equal(inverse, want_inverse)


def test_or_bytes_equals_bitwise_or_at_with_repeated_indices():
    from laptnet_cli.gt.raster import _or_bytes

    rng = np.random.default_rng(12)
    for n, size in ((0, 5), (1, 5), (300, 7), (5000, 4000)):  # (300, 7): every byte written many times
        index = rng.integers(0, size, n)
        mask = rng.integers(0, 256, n).astype(np.uint8)
        start = rng.integers(0, 256, size).astype(np.uint8)
        want, got = start.copy(), start.copy()
        np.bitwise_or.at(want, index, mask)
        _or_bytes(got, index, mask)
        np.testing.assert_array_equal(got, want)


def test_quads_with_a_layer_each_equal_quads_per_layer():
    from laptnet_cli.gt.raster import rasterise_layers

    rng = np.random.default_rng(13)
    centres = rng.uniform(-50, 50, (40, 2))
    angle = rng.uniform(0, np.pi, 40)
    half = np.array([[1, 1], [-1, 1], [-1, -1], [1, -1]]) * rng.uniform(0.3, 3, (40, 1, 2))
    rot = np.stack([np.stack([np.cos(angle), -np.sin(angle)], 1), np.stack([np.sin(angle), np.cos(angle)], 1)], 1)
    corners = centres[:, None] + np.einsum("nij,nkj->nki", rot, half)
    layer = rng.integers(0, 3, 40)
    got = rasterise_layers([(), (), ()], DEFAULT, quads=(corners, layer))
    want = rasterise_layers([(), (), ()], DEFAULT, quads=[corners[layer == c] for c in range(3)])
    np.testing.assert_array_equal(got, want)
    assert got.any(axis=(1, 2)).all()
    with pytest.raises(ValueError, match="layer indices"):
        rasterise_layers([(), ()], DEFAULT, quads=(corners, np.full(40, 2)))
