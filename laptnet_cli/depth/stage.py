"""``laptnet precompute-depth``: the depth maps of every selected sample into shards (spec §4).

Per sample :func:`laptnet_cli.depth.sample.sample_depth` (in a worker), per shard
:mod:`laptnet_cli.depth.format`; the run itself (options, resume, workers, progress, manifest) is
:func:`laptnet_cli.runtime.run_sharded_stage`.
"""

from __future__ import annotations

import os

import numpy as np

from laptnet_cli.conventions import CAMERA_CHANNELS, LIDAR_CHANNEL
from laptnet_cli.depth.blas import single_blas_thread, use_single_blas_thread
from laptnet_cli.depth.format import FORMAT, manifest_header, shard_table
from laptnet_cli.depth.sample import LidarSettings, lidar_files, sample_depth
from laptnet_cli.frames import check_image_size
from laptnet_cli.preprocessing import DEFAULT_FINAL_DIM, ImagePreprocessing, check_factors
from laptnet_cli.runtime import RunOptions, ShardedStage, print_whole, run_sharded_stage


class DepthStage(ShardedStage):
    """precompute-depth for :func:`run_sharded_stage`: one sample -> its pooled maps and point counts."""

    label = "depth"
    kind = FORMAT
    #: Samples per :meth:`compute_batch`: the LiDAR files of a batch and of the next one are
    #: announced to the kernel together (:func:`read_ahead`).
    batch = 16

    def __init__(self, factors, lidar: LidarSettings, final_dim=None, resize=None, crop=None):
        self.final_dim = tuple(DEFAULT_FINAL_DIM if final_dim is None else final_dim)
        self.factors = check_factors(self.final_dim, factors)
        self.lidar, self.resize, self.crop = lidar, resize, crop

    def prepare(self, dataset, samples, splits) -> dict:
        dataset.require_key_frames(samples, (LIDAR_CHANNEL,) + CAMERA_CHANNELS,
                                   "depth maps need LIDAR_TOP and all six cameras")
        cam0 = dataset.channel_data(samples[0].token, CAMERA_CHANNELS[0])
        size = (cam0.width, cam0.height)
        self.preprocessing = ImagePreprocessing.lss_eval(size, self.final_dim, self.resize, self.crop)
        for sample in samples:  # every camera of every sample, before anything is written
            for channel in CAMERA_CHANNELS:
                check_image_size(dataset.channel_data(sample.token, channel), sample, self.preprocessing.image_size)
        self._tokens = [s.token for s in samples]  # for compute_batch's read-ahead
        self._order = {token: i for i, token in enumerate(self._tokens)}
        self._advised = 0  # samples before this index had their files announced (this process)
        self.covered = {d: np.zeros(len(CAMERA_CHANNELS), np.int64) for d in self.factors}
        self.points = np.zeros(len(CAMERA_CHANNELS), np.int64)
        return manifest_header(dataset, self.preprocessing, self.factors, self.lidar, splits)

    def compute(self, dataset, token: str) -> tuple:
        return sample_depth(dataset, dataset.sample(token), self.preprocessing, self.factors, self.lidar)

    def compute_batch(self, dataset, tokens: list) -> list:
        """:meth:`compute` of each token, after asking the kernel to read the LiDAR files of this
        batch and of the same number of samples after it (GT order) in the background (each
        sample's files once per process)."""
        order = self.__dict__.get("_order")
        if order is not None and tokens:
            first = order.get(tokens[0], 0)
            start, stop = max(first, self._advised), order.get(tokens[-1], first) + 1 + len(tokens)
            if first < self._advised - 2 * len(tokens):  # back to an earlier part of the plan
                start = first
            if stop > start:
                read_ahead([path for token in self._tokens[start:stop]
                            for path in lidar_files(dataset, dataset.sample(token), self.lidar.nsweeps)])
                self._advised = stop
        use_single_blas_thread()  # set by precompute_depth already, but not in a spawned worker
        return [self.compute(dataset, token) for token in tokens]

    def write_shard(self, writer, i: int, tokens: list, results: list, skipped=None) -> None:
        maps, counts = [m for m, _ in results], [c for _, c in results]
        table = shard_table(tokens, maps, counts, self.factors, CAMERA_CHANNELS)
        writer.write_table(i, table, **({"skipped": skipped} if skipped else {}))

    def count(self, result) -> None:
        maps, counts = result
        for d in self.factors:
            self.covered[d] += (maps[d] > 0).reshape(len(CAMERA_CHANNELS), -1).sum(axis=1)
        self.points += counts

    def summary(self, run: dict) -> dict:
        n_cams, computed = len(CAMERA_CHANNELS), run["computed"]
        coverage = {}
        for d in self.factors:
            cells = computed * (self.final_dim[0] // d) * (self.final_dim[1] // d)
            coverage[d] = (self.covered[d] / cells).tolist() if cells else [float("nan")] * n_cams
        return {
            "coverage": coverage,
            "mean_points": (self.points / computed).tolist() if computed else [float("nan")] * n_cams,
            "preprocessing": self.preprocessing.to_dict(),
        }

    def print_details(self, summary: dict, console) -> None:
        print_summary(summary, self.factors, console)


def read_ahead(paths) -> None:
    """``posix_fadvise(WILLNEED)`` on each file: the kernel starts reading it into the page cache
    and the call returns at once. On a dataset read for the first time (files not yet cached) the
    LiDAR reads then overlap the computation of the samples before them instead of stalling each
    sample. Best effort: files that cannot be opened are left to the read that reports them; a
    no-op where the platform has no ``posix_fadvise``."""
    advise = getattr(os, "posix_fadvise", None)
    if advise is None:
        return
    for path in paths:
        try:
            fd = os.open(path, os.O_RDONLY)
        except OSError:
            continue
        try:
            advise(fd, 0, 0, os.POSIX_FADV_WILLNEED)
        except OSError:
            pass
        finally:
            os.close(fd)


def precompute_depth(
    dataroot,
    version: str,
    out,
    splits=None,
    factors=(16,),
    lidar: LidarSettings = LidarSettings(),
    final_dim=None,
    resize=None,
    crop=None,
    **run,
) -> dict:
    """Write the depth shards of every selected sample (spec §4) and, when all are done, the manifest.

    Resumable: shards finished by an earlier run with the same settings are kept. ``on_error="skip"``
    leaves out a sample whose LiDAR data is missing or corrupt (its rows are absent; the manifest's
    ``skipped`` names it and the reason). Returns a summary dict (samples, computed, seconds,
    coverage per factor and camera, skipped, manifest path or None). ``run``: the options of every sharded
    stage (:class:`~laptnet_cli.runtime.RunOptions`).
    """
    stage = DepthStage(factors, lidar, final_dim, resize, crop)
    with single_blas_thread():  # the projection's products (laptnet_cli.depth.blas); forked workers inherit it
        return run_sharded_stage(stage, dataroot, version, out, splits=splits, run=RunOptions(**run))


def print_summary(summary: dict, factors, console) -> None:
    """The fraction of feature cells that got a depth, per camera and factor, and points per image."""
    from rich.table import Table

    if summary["computed"]:
        table = Table(title="feature cells with a depth (samples computed in this run)")
        table.add_column("camera")
        for d in factors:
            table.add_column(f"d={d}", justify="right")
        table.add_column("points/image", justify="right")
        for c, name in enumerate(CAMERA_CHANNELS):
            table.add_row(
                name, *[f"{100 * summary['coverage'][d][c]:.1f} %" for d in factors], f"{summary['mean_points'][c]:.0f}"
            )
        print_whole(console, table)
