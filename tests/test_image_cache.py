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
