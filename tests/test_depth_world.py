"""precompute-depth on a hand-made moving-ego world, checked against the devkit's transform chain.

The world and the independent reference (the devkit steps with pyquaternion, a Python loop for the
pooling) are in tests/depth_world.py; the devkit itself is the oracle of the last test.
"""

from __future__ import annotations

import numpy as np
import pytest

from depth_world import CAMS, PLATE_DEPTH, PLATE_SAMPLE, VERSION, make_world, raw_tables, reference_maps
from oracles import require


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    return make_world(tmp_path_factory.mktemp("depthworld"), images=True)


@pytest.fixture(scope="module")
def run_world(world, tmp_path_factory):
    """Run the command once per setting and return the reader."""
    from laptnet_cli.cli import main
    from laptnet_cli.depth import DepthMaps

    cache = {}

    def run(nsweeps=1, factors=(16,)):
        key = (nsweeps, tuple(factors))
        if key not in cache:
            out = tmp_path_factory.mktemp("depth_out")
            args = ["precompute-depth", "--dataroot", str(world), "--version", VERSION, "--out", str(out),
                    "--nsweeps", str(nsweeps), "--workers", "1"]
            for d in factors:
                args += ["--downsample", str(d)]
            main(args)  # returns normally on success (exits only on errors)
            cache[key] = DepthMaps.open(out)
        return cache[key]

    return run


def test_maps_equal_the_devkit_chain_reference(world, run_world):
    depth = run_world(nsweeps=1, factors=(16, 4))
    for sample in ("scene-0001_k1", "scene-0002_k2"):
        got = depth.get(sample)
        for d in (16, 4):
            ref, ref_counts = reference_maps(world, sample, d)
            np.testing.assert_array_equal(got.maps[d].astype(np.float16), ref)
            np.testing.assert_array_equal(got.n_points, ref_counts)
        assert (got.maps[16] > 0).mean() > 0.3  # not a trivially empty case


def test_multisweep_maps_equal_the_reference(world, run_world):
    depth = run_world(nsweeps=3)
    ref, ref_counts = reference_maps(world, "scene-0001_k2", 16, nsweeps=3)
    got = depth.get("scene-0001_k2")
    np.testing.assert_array_equal(got.maps[16].astype(np.float16), ref)
    np.testing.assert_array_equal(got.n_points, ref_counts)


def test_camera_time_ego_pose_matters_in_this_world(world):
    """Sanity of the test world: the ego pose at LiDAR time would move CAM_FRONT points by > 0.2 m."""
    t = raw_tables(world)
    lidar = t["ego_pose"]["ep_scene-0001_lidar1"]["translation"]
    cam = t["ego_pose"]["ep_scene-0001_k1_CAM_FRONT"]["translation"]
    assert np.linalg.norm(np.subtract(lidar, cam)) > 0.2


def test_plate_depth_at_its_projected_centre(run_world):
    """The plate is 10 m in front of CAM_FRONT (at camera time): the cells it fills read 10 m."""
    depth = run_world(nsweeps=1, factors=(16, 4))
    m = depth.get(PLATE_SAMPLE).maps
    cam = CAMS.index("CAM_FRONT")
    # Its centre lies on the optical axis: u = r cx - x0 = 0.22 * 816.3 = 179.6, v = 0.22 * 491.5 - 48 = 60.1.
    r, c = int(60.13 // 16), int(179.586 // 16)
    assert m[16][cam, r, c] == np.float16(PLATE_DEPTH)
    # The plate spans +-1 m at 10 m: +-27.9 px; the 4-px cells well inside it all read 10 m.
    block = m[4][cam, int((60.13 - 20) // 4) + 1 : int((60.13 + 20) // 4),
                 int((179.586 - 20) // 4) + 1 : int((179.586 + 20) // 4)]
    assert block.size > 50 and (block == np.float16(PLATE_DEPTH)).all()


def test_more_sweeps_raise_coverage_and_static_depths_stay_put(run_world):
    one, three = run_world(nsweeps=1), run_world(nsweeps=3)
    for sample in ("scene-0001_k2", "scene-0002_k1"):
        a, b = one.get(sample).maps[16], three.get(sample).maps[16]
        assert (b > 0).sum() > (a > 0).sum()
        both = (a > 0) & (b > 0)
        diff = b[both].astype(np.float64) - a[both].astype(np.float64)
        assert (diff <= 1e-3).all()  # a min over more points
        assert np.median(np.abs(diff)) < 0.1  # mostly the same surfaces, a little closer at most
    # The first sample of a scene has no earlier sweep: identical maps.
    np.testing.assert_array_equal(one.get("scene-0001_k0").maps[16], three.get("scene-0001_k0").maps[16])
    # Motion compensated: the static plate, seen in three sweeps taken 0.25 s apart while the ego
    # moved 2 m each time, still reads exactly 10 m in CAM_FRONT (uncompensated sweeps would put
    # its points metres nearer or farther, and the min would move).
    cam = CAMS.index("CAM_FRONT")
    a, b = one.get(PLATE_SAMPLE).maps[16][cam], three.get(PLATE_SAMPLE).maps[16][cam]
    assert b[3, 11] == np.float16(PLATE_DEPTH) and a[3, 11] == np.float16(PLATE_DEPTH)
    assert three.get(PLATE_SAMPLE).n_points[cam] > 2 * one.get(PLATE_SAMPLE).n_points[cam]


@pytest.mark.oracle
def test_point_sets_match_the_devkit(world):
    """Our chain (camera_geometry + lidar_sweeps + project) vs NuScenesExplorer.map_pointcloud_to_image."""
    nuscenes = require("nuscenes.nuscenes")
    from laptnet_cli.depth.pooling import project_points
    from laptnet_cli.frames import camera_geometry
    from laptnet_cli.nuscenes import NuScenesDataset, lidar_sweeps
    from laptnet_cli.preprocessing import ImagePreprocessing

    nusc = nuscenes.NuScenes(version=VERSION, dataroot=str(world), verbose=False)
    ds = NuScenesDataset(world, VERSION)
    identity = ImagePreprocessing((1600, 900), (900, 1600), 1.0, (0, 0, 1600, 900))  # K' = K: raw image pixels
    for sample_token in ("scene-0001_k1", "scene-0002_k0"):
        sample = ds.sample(sample_token)
        (points, global_from_lidar, _), = lidar_sweeps(ds, sample.data["LIDAR_TOP"], 1)
        cam_from_global, Ks = camera_geometry(ds, sample, identity)
        for c, cam in enumerate(CAMS):
            dk_pts, dk_depth, _ = nusc.explorer.map_pointcloud_to_image(sample.data["LIDAR_TOP"], sample.data[cam])
            # Ours, in float64, with the devkit's strict mask (depth > 1, 1 < u < W-1, 1 < v < H-1).
            cam_pts = points[:, :3].astype(np.float64) @ (cam_from_global[c] @ global_from_lidar)[:3, :3].T
            cam_pts += (cam_from_global[c] @ global_from_lidar)[:3, 3]
            z = cam_pts[:, 2]
            with np.errstate(divide="ignore", invalid="ignore"):
                u = Ks[c, 0, 0] * cam_pts[:, 0] / z + Ks[c, 0, 2]
                v = Ks[c, 1, 1] * cam_pts[:, 1] / z + Ks[c, 1, 2]
            mask = (z > 1) & (u > 1) & (u < 1599) & (v > 1) & (v < 899)
            ours = np.column_stack([u[mask], v[mask], z[mask]])
            theirs = np.column_stack([dk_pts[0], dk_pts[1], dk_depth])
            # Both keep the points in file order; the devkit's float32 chain is ~0.02 px off.
            assert len(ours) > 100 and len(ours) == len(theirs)
            np.testing.assert_allclose(ours, theirs, atol=0.05)
            # Our projection routine keeps exactly the points of its own (spec §4) mask: z > 1 and the
            # half-open 0 <= u < W, 0 <= v < H, a superset of the devkit's strict one; in file order,
            # in pixel (floor(v), floor(u)).
            proj = project_points(points, (cam_from_global[c] @ global_from_lidar)[None], Ks[c][None], (900, 1600))
            spec_mask = (z > 1) & (u >= 0) & (u < 1600) & (v >= 0) & (v < 900)
            assert not (mask & ~spec_mask).any() and mask.sum() > 100  # the devkit's set is inside ours
            assert len(proj.z) == spec_mask.sum()
            np.testing.assert_allclose(proj.z, z[spec_mask], rtol=1e-12)
            np.testing.assert_array_equal(proj.row, np.floor(v[spec_mask]).astype(np.int64))
            np.testing.assert_array_equal(proj.col, np.floor(u[spec_mask]).astype(np.int64))
