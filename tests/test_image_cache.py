"""--image-cache: a cached read gives exactly the arrays a fresh read gives, within its byte budget."""

from __future__ import annotations

import pickle
import shutil

import numpy as np
import pytest

from laptnet_cli.batches.augment import Augment
from laptnet_cli.batches.image_cache import ImageCache
from laptnet_cli.batches.reader import SampleReader
from laptnet_cli.errors import LaptnetError

VERSION = "v1.0-synth"


def _reader(inputs, cache: int, root=None):
    from laptnet_cli.depth.format import DepthMaps
    from laptnet_cli.gt.format import GroundTruth
    from laptnet_cli.runtime import load_dataset

    gt, depth = GroundTruth.open(inputs["gt"]), DepthMaps.open(inputs["depth"])
    dataset = load_dataset(root or inputs["root"], VERSION, None, False)
    return SampleReader(dataset, gt.out, depth.out, ["vehicle"], (16,), depth.preprocessing, gt.grid,
                        image_cache=cache), gt.tokens


def test_cached_reads_equal_fresh_reads_with_every_augmentation(train_inputs):
    fresh, tokens = _reader(train_inputs, 0)
    cached, _ = _reader(train_inputs, 1 << 30)
    assert fresh.images is None
    tokens = tokens[:3]
    for epoch in range(3):  # the first pass fills the cache, the later ones read from it (flipped or not)
        for k, token in enumerate(tokens):
            a = fresh.read(token, np.random.default_rng([epoch, k]), Augment(image_flip=0.5))
            b = cached.read(token, np.random.default_rng([epoch, k]), Augment(image_flip=0.5))
            assert a.keys() == b.keys()
            for key in a:
                assert np.array_equal(a[key], b[key]), (epoch, token, key)
            assert b["images"].flags.writeable  # the batch owns its copy, not a view of the cache
    assert len(cached.images) == 6 * len(tokens)
    image = next(iter(cached.images._images.values()))
    assert not image.flags.writeable and cached.images.used == 6 * len(tokens) * image.nbytes


def test_the_cache_stops_filling_at_its_budget_and_is_per_process(train_inputs):
    one, tokens = _reader(train_inputs, 0)
    size = one.read(tokens[0])["images"][0].nbytes  # one preprocessed image (3, fH, fW) uint8
    reader, _ = _reader(train_inputs, 8 * size + size // 2)  # room for 8 of the 12 images of two samples
    reader.read(tokens[0])
    reader.read(tokens[1])
    assert len(reader.images) == 8 and reader.images.used == 8 * size <= reader.images.budget
    reader.read(tokens[1])
    assert len(reader.images) == 8  # full: it keeps what it has
    copy = pickle.loads(pickle.dumps(reader))  # what a loader process gets: the budget, not the images
    assert copy.images.budget == reader.images.budget and len(copy.images) == 0 and copy.images.used == 0


def test_a_bad_image_is_not_cached_and_fails_every_time(train_inputs, tmp_path):
    root = tmp_path / "root"
    shutil.copytree(train_inputs["root"], root)
    reader, tokens = _reader(train_inputs, 1 << 30, root=root)
    name = reader.dataset.channel_data(tokens[0], "CAM_FRONT").filename
    data = (root / name).read_bytes()
    (root / name).write_bytes(data[: len(data) // 2])  # truncated
    for _ in range(2):
        with pytest.raises(LaptnetError, match="truncated JPEG"):
            reader.read(tokens[0])
    assert name not in reader.images._images


def test_image_cache_unit():
    cache, calls = ImageCache(100), []

    def load(n):
        calls.append(n)
        return np.zeros(n, np.uint8)

    assert cache.get("a", lambda: load(60)).nbytes == 60
    assert cache.get("a", lambda: load(60)).nbytes == 60 and calls == [60]  # served from the cache
    cache.get("b", lambda: load(50))  # 110 > 100: not kept
    cache.get("b", lambda: load(50))
    assert calls == [60, 50, 50] and len(cache) == 1 and cache.used == 60


def test_the_kept_camera_geometry_is_a_fresh_composition_and_no_read_changes_it(train_inputs):
    """SampleReader.geometry keeps K' and grid_from_cam per sample: every later read (flipped, BEV-augmented)
    gets the matrices that frames.camera_geometry and frames.grid_from_cam compose afresh, read-only."""
    from laptnet_cli.batches.augment import bev_augmentation, image_flip_matrix
    from laptnet_cli.frames import camera_geometry, grid_from_cam

    reader, tokens = _reader(train_inputs, 0)
    token = tokens[0]
    sample = reader.dataset.sample(token)
    k_fresh = camera_geometry(reader.dataset, sample, reader.preprocessing, reader.cameras)[1]
    to_grid_fresh = grid_from_cam(reader.dataset, sample, reader.cameras)
    augment = Augment(image_flip=0.5, bev_rotation=22.5, bev_flip=0.5)
    for k in range(6):  # the first read composes and keeps, the later ones take what was kept
        rng, copy = np.random.default_rng([7, k]), np.random.default_rng([7, k])
        inputs, flip, aug = reader.lift_inputs(token, rng, augment)
        # the same draws by hand (reader.lift_inputs' order: flip, angle, y-flip)
        assert flip == bool(copy.random() < 0.5)
        angle, flip_y = copy.uniform(-22.5, 22.5), bool(copy.random() < 0.5)
        k_expected = image_flip_matrix(reader.preprocessing.final_dim) @ k_fresh if flip else k_fresh
        np.testing.assert_array_equal(inputs["inv_intrinsics"], np.linalg.inv(k_expected).astype(np.float32))
        np.testing.assert_array_equal(inputs["grid_from_cam"],
                                      (bev_augmentation(angle, flip_y) @ to_grid_fresh).astype(np.float32))
    intrinsics, to_grid, _ = reader.geometry(token)
    assert not intrinsics.flags.writeable and not to_grid.flags.writeable
    np.testing.assert_array_equal(intrinsics, k_fresh)
    np.testing.assert_array_equal(to_grid, to_grid_fresh)
    assert len(reader._frames) == 1
    assert pickle.loads(pickle.dumps(reader))._frames == {}  # a loader process composes its own
