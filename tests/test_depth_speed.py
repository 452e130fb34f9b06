"""The speed measures of precompute-depth keep its results: one BLAS thread, read-ahead, blocks.

(The speed itself is measured by bench/bench_preprocess.py and bench/bench_depth.py, not here.)
"""

import os

import numpy as np

from depth_world import VERSION, make_world
from laptnet_cli.depth import blas, pooling
from laptnet_cli.depth.pooling import project_points, project_points_fast
from laptnet_cli.depth.sample import LidarSettings, lidar_files
from laptnet_cli.depth.stage import DepthStage, read_ahead
from laptnet_cli.nuscenes import NuScenesDataset
from laptnet_cli.preprocessing import ImagePreprocessing

PREP = ImagePreprocessing.lss_eval((1600, 900))


def test_single_blas_thread_sets_one_and_restores():
    import cv2  # noqa: F401  (brings its own OpenBLAS: numpy's must be the one set all the same)
    import numpy as np

    fns = blas._openblas()
    with blas.single_blas_thread():
        assert all(get() == 1 for get, _ in fns)
    if not fns:  # no OpenBLAS: a no-op
        return
    before = [get() for get, _ in fns]
    try:
        for _, set_ in fns:
            set_(2)
        with blas.single_blas_thread():
            assert all(get() == 1 for get, _ in fns)
            np.ones((3, 3)) @ np.ones((3, 3))
        assert all(get() == 2 for get, _ in fns)
    finally:
        for (_, set_), count in zip(fns, before, strict=True):
            set_(count)


def test_fast_projection_in_several_cull_blocks_equals_the_reference(monkeypatch):
    """A cloud longer than the cull's block (here made small): the same points as the reference."""
    monkeypatch.setattr(pooling, "_CULL_CHUNK", 1000)
    rng = np.random.default_rng(3)
    K = PREP.intrinsics([[1266.4, 0, 816.3], [0, 1266.4, 491.5], [0, 0, 1]])
    mats = np.stack([np.eye(4), np.diag([-1.0, 1.0, -1.0, 1.0])])  # looking along +z and -z
    cloud = (rng.normal(size=(4500, 3)) * 20).astype(np.float32)
    ref = project_points(cloud, mats, np.stack([K, K]), PREP.final_dim)
    fast = project_points_fast(cloud, mats, np.stack([K, K]), PREP.final_dim)
    assert len(ref.z) > 100
    ref_order, fast_order = (np.lexsort((p.z, p.col, p.row, p.cam)) for p in (ref, fast))
    for field in ("cam", "row", "col", "z"):
        a, b = getattr(ref, field)[ref_order], getattr(fast, field)[fast_order]
        assert a.dtype == b.dtype
        np.testing.assert_array_equal(a, b)


def test_batches_with_read_ahead_equal_sample_by_sample(tmp_path, monkeypatch):
    world = make_world(tmp_path / "world", n_ground=2000, n_wall=2000)
    ds = NuScenesDataset(world, VERSION, use_cache=False)
    samples = ds.samples()
    stage = DepthStage((16, 8), LidarSettings(nsweeps=3))
    stage.prepare(ds, samples, None)
    tokens = [s.token for s in samples]
    one = [stage.compute(ds, t) for t in tokens]
    with blas.single_blas_thread():  # compute_batch sets one thread (for spawned workers): restored here
        batched = stage.compute_batch(ds, tokens[:2]) + stage.compute_batch(ds, tokens[2:])
    for (maps_a, n_a), (maps_b, n_b) in zip(one, batched, strict=True):
        np.testing.assert_array_equal(n_a, n_b)
        for d in (16, 8):
            assert maps_a[d].tobytes() == maps_b[d].tobytes()
    files = lidar_files(ds, samples[-1], 3)
    assert 1 <= len(files) <= 3 and all(p.exists() for p in files)
    advised = []

    def advise(fd, offset, length, what):  # records which file the kernel was asked to read ahead
        advised.append((os.readlink(f"/proc/self/fd/{fd}"), offset, length, what))

    if hasattr(os, "posix_fadvise") and os.path.isdir("/proc/self/fd"):
        monkeypatch.setattr(os, "posix_fadvise", advise)
        read_ahead(files + [tmp_path / "missing.pcd.bin"])  # a missing file is left to the read that reports it
        assert advised == [(str(p.resolve()), 0, 0, os.POSIX_FADV_WILLNEED) for p in files]
