"""The depth core (projection + pooled closest point) against brute force and analytic cases."""

import math

import numpy as np
import pytest

from laptnet_cli.depth.pooling import depth_maps, pool_min_depth, project_points
from laptnet_cli.preprocessing import ImagePreprocessing

PREP = ImagePreprocessing.lss_eval((1600, 900))
FINAL = PREP.final_dim


def random_rotation(rng):
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 0] = -q[:, 0]
    return q


def brute_force(points, cam_poses, Ks, final_dim, factor, min_depth=1.0):
    """Per camera: a full-size closest-point depth image by a Python loop, then a min-pool loop.

    ``cam_poses`` are (R, t) mapping camera -> points frame, so a point's camera coordinates are
    R^T (p - t).
    """
    f_h, f_w = final_dim
    maps, counts = [], []
    for (rot, t), K in zip(cam_poses, Ks, strict=True):
        image = [[math.inf] * f_w for _ in range(f_h)]
        count = 0
        for p in points:
            x, y, z = rot.T @ (np.asarray(p[:3], float) - t)
            if z <= min_depth:
                continue
            u = K[0][0] * (x / z) + K[0][1] * (y / z) + K[0][2]
            v = K[1][0] * (x / z) + K[1][1] * (y / z) + K[1][2]
            if 0 <= u < f_w and 0 <= v < f_h:
                count += 1
                r, c = int(math.floor(v)), int(math.floor(u))
                image[r][c] = min(image[r][c], z)
        pooled = np.zeros((f_h // factor, f_w // factor))
        for r in range(f_h // factor):
            for c in range(f_w // factor):
                block = [image[i][j] for i in range(r * factor, (r + 1) * factor)
                         for j in range(c * factor, (c + 1) * factor)]
                best = min(block)
                pooled[r, c] = 0.0 if best == math.inf else best
        maps.append(pooled)
        counts.append(count)
    return np.stack(maps), np.array(counts)


def as_matrix(rot, t):
    """cam_from_frame of a camera with pose (R, t) camera -> frame."""
    m = np.eye(4)
    m[:3, :3] = rot.T
    m[:3, 3] = -rot.T @ t
    return m


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_matches_brute_force_on_random_clouds_and_poses(seed):
    rng = np.random.default_rng(seed)
    n_cams = 6
    poses = [(random_rotation(rng), rng.uniform(-3, 3, 3)) for _ in range(n_cams)]
    K = np.array([[1266.4, 0, 816.3], [0, 1266.4, 491.5], [0, 0, 1]])
    Ks = [PREP.intrinsics(K * np.array([[rng.uniform(0.6, 1.2)], [rng.uniform(0.6, 1.2)], [1]])) for _ in range(n_cams)]
    # Points mostly in front of each camera (so that many land), plus uniform clutter around.
    pts = [rng.uniform(-40, 40, (600, 3))]
    for rot, t in poses:
        local = np.column_stack([rng.uniform(-8, 8, 250), rng.uniform(-3, 3, 250), rng.uniform(0.2, 40, 250)])
        pts.append(local @ rot.T + t)
    points = np.concatenate(pts)
    mats = np.stack([as_matrix(r, t) for r, t in poses])
    for factors in ([16], [8, 4], [1, 16]):
        # Split the cloud into two "sweeps" in the same frame: the result must not depend on it.
        half = len(points) // 2
        maps, counts = depth_maps([(points[:half], np.eye(4)), (points[half:], np.eye(4))], mats, np.stack(Ks), FINAL,
                                  factors)
        for d in factors:
            ref, ref_counts = brute_force(points, poses, Ks, FINAL, d)
            assert maps[d].dtype == np.float16 and maps[d].shape == (n_cams, 128 // d, 352 // d)
            np.testing.assert_array_equal(maps[d], ref.astype(np.float16))
            np.testing.assert_array_equal(counts, ref_counts)
            assert (maps[d] > 0).sum() > 20  # the case is not trivially empty


def test_sweep_transform_is_applied_before_the_camera():
    """A point given in a LiDAR frame displaced by global_from_lidar lands where the moved point does."""
    rng = np.random.default_rng(5)
    rot, t = random_rotation(rng), rng.uniform(-1000, 1000, 3)  # far from the origin: float64 matters
    lidar_from = np.eye(4)
    lidar_from[:3, :3], lidar_from[:3, 3] = rot, t
    cam = np.eye(4)
    K = PREP.intrinsics(np.array([[1266.4, 0, 816.3], [0, 1266.4, 491.5], [0, 0, 1]]))
    pts_global = np.column_stack([rng.uniform(-5, 5, 2000), rng.uniform(-2, 2, 2000), rng.uniform(2, 30, 2000)])
    pts_lidar = (pts_global - t) @ rot  # R^T (p - t) row-wise
    a, ca = depth_maps([(pts_lidar, lidar_from)], cam[None], K[None], FINAL, [8])
    b, cb = depth_maps([(pts_global, np.eye(4))], cam[None], K[None], FINAL, [8])
    np.testing.assert_array_equal(ca, cb)
    np.testing.assert_allclose(a[8].astype(np.float64), b[8].astype(np.float64), rtol=1e-3)


def test_flat_wall_gives_its_distance_in_every_covered_cell():
    K = PREP.intrinsics(np.array([[1266.4, 0, 816.3], [0, 1266.4, 491.5], [0, 0, 1]]))
    dist = 12.0
    xs, ys = np.meshgrid(np.arange(-40, 40, 0.05), np.arange(-12, 12, 0.05))
    wall = np.column_stack([xs.ravel(), ys.ravel(), np.full(xs.size, dist)])
    maps, counts = depth_maps([(wall, np.eye(4))], np.eye(4)[None], K[None], FINAL, [16, 4])
    for d in (16, 4):
        assert (maps[d] == np.float16(dist)).all()  # the wall covers the whole field of view
    # A wall only over the left half of the image: covered cells get 12 m, the others stay 0.
    half = wall[wall[:, 0] < 0]
    maps, _ = depth_maps([(half, np.eye(4))], np.eye(4)[None], K[None], FINAL, [16])
    u_edge = K[0, 2]  # x = 0 projects to u = cx' = 179.6: pooled column c is hit iff 16 c < 179.6
    covered = np.arange(22) * 16 < u_edge
    m = maps[16][0]
    assert covered.sum() == 12
    assert (m[:, covered] == np.float16(dist)).all() and (m[:, ~covered] == 0).all()


def test_closest_point_wins_and_empty_cells_are_zero():
    K = np.array([[10.0, 0, 0], [0, 10.0, 0], [0, 0, 1]])
    # u = 10 x / z, v = 10 y / z: all three points in pixel (5, 5), depths 3, 2.5, 9 -> 2.5.
    pts = np.array([[1.5, 1.5, 3.0], [1.25, 1.25, 2.5], [4.5, 4.5, 9.0]])
    maps, counts = depth_maps([(pts, np.eye(4))], np.eye(4)[None], K[None], (16, 16), [1, 4])
    assert maps[1][0, 5, 5] == np.float16(2.5) and (np.delete(maps[1][0].ravel(), 5 * 16 + 5) == 0).all()
    assert maps[4][0, 1, 1] == np.float16(2.5) and maps[4][0].sum() == np.float16(2.5)
    assert counts.tolist() == [3]


def test_cell_borders_follow_the_floor_rule():
    # K' = diag(8, 8) with no offset: u = 8 x / z, v = 8 y / z; dyadic values give exact u, v.
    K = np.array([[8.0, 0, 0], [0, 8.0, 0], [0, 0, 1]])
    final, d = (32, 64), 16
    pts = np.array(
        [
            [8.0, 0.0, 4.0],  # u = 16 exactly: pooled column 1, row 0
            [7.9375, 4.0, 2.0],  # u = 31.75, v = 16 exactly: column 1, row 1
            [0.0, 0.0, 2.0],  # u = v = 0: kept, cell (0, 0)
            [16.0, 0.0, 2.0],  # u = 64 = fW: dropped
            [0.0, 8.0, 2.0],  # v = 32 = fH: dropped
            [-0.001, 0.0, 2.0],  # u < 0: dropped
            [0.5, 0.5, 1.0],  # z = 1 exactly: dropped (z <= 1 m)
        ]
    )
    proj = project_points(pts, np.eye(4)[None], K[None], final)
    assert sorted(zip(proj.row.tolist(), proj.col.tolist(), strict=True)) == [(0, 0), (0, 16), (16, 31)]
    maps = pool_min_depth(proj, 1, final, [d])[d][0]
    expected = np.zeros((2, 4))
    expected[0, 1], expected[1, 1], expected[0, 0] = 4.0, 2.0, 2.0
    np.testing.assert_array_equal(maps, expected.astype(np.float16))


def test_points_behind_the_camera_or_outside_never_appear():
    K = PREP.intrinsics(np.array([[1266.4, 0, 816.3], [0, 1266.4, 491.5], [0, 0, 1]]))
    rng = np.random.default_rng(3)
    front = np.column_stack([rng.uniform(-3, 3, 500), rng.uniform(-1, 1, 500), rng.uniform(5, 20, 500)])
    behind = front * np.array([1, 1, -1])  # the mirror images would project inside the image
    far_side = front + np.array([60, 0, 0]) * np.sign(front[:, :1])  # far outside the horizontal field of view
    maps, counts = depth_maps([(np.concatenate([behind, far_side]), np.eye(4))], np.eye(4)[None], K[None], FINAL, [16])
    assert counts.tolist() == [0] and not maps[16].any()
    near = front * np.array([1, 1, 0]) + np.array([0, 0, 0.99])  # 0 < z <= 1: dropped too
    maps, counts = depth_maps([(near, np.eye(4))], np.eye(4)[None], K[None], FINAL, [16])
    assert counts.tolist() == [0] and not maps[16].any()


def test_no_sweeps_gives_empty_maps():
    maps, counts = depth_maps([], np.tile(np.eye(4), (6, 1, 1)), np.tile(np.eye(3), (6, 1, 1)), FINAL, [16])
    assert maps[16].shape == (6, 8, 22) and not maps[16].any() and counts.tolist() == [0] * 6


def _sorted(proj):
    order = np.lexsort((proj.z, proj.col, proj.row, proj.cam))
    return [getattr(proj, f)[order] for f in ("cam", "row", "col", "z")]


def _edge_cloud(rng, mats, Ks, final_dim, n, min_depth):
    """Points whose float64 (u, v, z) lie right at the image edges, pixel borders and z = min_depth."""
    f_h, f_w = final_dim
    c = rng.integers(0, len(mats), n)
    u = rng.choice([0.0, f_w, 1.0 * rng.integers(0, f_w + 1), rng.uniform(-1, f_w + 1)], n)
    v = rng.choice([0.0, f_h, 1.0 * rng.integers(0, f_h + 1), rng.uniform(-1, f_h + 1)], n)
    z = rng.choice([min_depth, np.nextafter(min_depth, 2), np.nextafter(min_depth, 0), 1.0 + rng.exponential(20)], n)
    u = u + rng.choice([0.0, 1e-12, -1e-12], n) * f_w
    v = v + rng.choice([0.0, 1e-12, -1e-12], n) * f_h
    uv1 = np.stack([u, v, np.ones(n)], -1)
    p_cam = np.einsum("nij,nj->ni", np.linalg.inv(Ks[c]), uv1) * z[:, None]
    inv = np.linalg.inv(mats[c])
    return np.einsum("nij,nj->ni", inv[:, :3, :3], p_cam) + inv[:, :3, 3]


@pytest.mark.parametrize("seed", range(12))
def test_fast_projection_equals_the_float64_reference(seed):
    """The float32-culled projection keeps exactly the points, pixels and depths of project_points."""
    from laptnet_cli.depth.pooling import project_points_fast

    rng = np.random.default_rng(100 + seed)
    n_cams = int(rng.integers(1, 7))
    mats = np.stack([as_matrix(random_rotation(rng), rng.normal(size=3) * 3) for _ in range(n_cams)])
    f = rng.uniform(100, 2000, n_cams)
    Ks = np.stack([PREP.intrinsics([[fi, rng.uniform(-5, 5), rng.uniform(600, 1000)],
                                    [0, fi * rng.uniform(0.9, 1.1), rng.uniform(350, 550)], [0, 0, 1]])
                   for fi in f])
    min_depth = float(rng.choice([1.0, 0.0, 0.5, 2.5]))
    cloud = np.concatenate([rng.normal(size=(20000, 3)) * rng.uniform(5, 60),
                            _edge_cloud(rng, mats, Ks, FINAL, 20000, min_depth)])
    if seed % 3 == 2:  # far from the origin: a large float32 bound, the cull's margin at its widest
        offset = rng.normal(size=3) * 2000
        cloud, mats = cloud + offset, mats @ as_matrix(np.eye(3), offset)  # the same scene, moved
    # float32 like .pcd.bin: the edge points then sit within a float32 rounding of the edges, where
    # only the cull's margin keeps them (float64 input takes the reference itself)
    cloud = cloud.astype(np.float32)
    ref = project_points(cloud, mats, Ks, FINAL, min_depth)
    fast = project_points_fast(cloud, mats, Ks, FINAL, min_depth)
    assert len(ref.z) > 100
    for a, b in zip(_sorted(ref), _sorted(fast), strict=True):
        assert a.dtype == b.dtype
        np.testing.assert_array_equal(a, b)
    sweeps = [(cloud, np.eye(4))]
    maps_ref, n_ref = depth_maps(sweeps, mats, Ks, FINAL, (16, 8), min_depth, project=project_points)
    maps_fast, n_fast = depth_maps(sweeps, mats, Ks, FINAL, (16, 8), min_depth)
    np.testing.assert_array_equal(n_ref, n_fast)
    for d in (16, 8):
        assert maps_ref[d].tobytes() == maps_fast[d].tobytes()


def test_fast_projection_falls_back_on_non_finite_or_huge_points():
    from laptnet_cli.depth.pooling import project_points_fast

    K = PREP.intrinsics([[1266.4, 0, 816.3], [0, 1266.4, 491.5], [0, 0, 1]])
    pts = np.array([[0.0, 0.0, 10.0], [np.nan, 0.0, 10.0], [0.1, 0.1, 1e38], [np.inf, 0, 5]])
    ref = project_points(pts, np.eye(4)[None], K[None], FINAL)
    fast = project_points_fast(pts, np.eye(4)[None], K[None], FINAL)
    for a, b in zip(_sorted(ref), _sorted(fast), strict=True):
        np.testing.assert_array_equal(a, b)


def test_camera_counts_equal_bincount_sorted_or_not():
    from laptnet_cli.depth.pooling import camera_counts

    rng = np.random.default_rng(5)
    for cam in (np.zeros(0, np.int64), np.array([2]), np.sort(rng.integers(0, 6, 500)), rng.integers(0, 6, 500),
                np.array([0, 0, 5, 5]), np.array([3, 1])):
        got = camera_counts(cam, 6)
        assert got.dtype == np.int64
        np.testing.assert_array_equal(got, np.bincount(cam, minlength=6))
