"""``laptnet precompute-depth``: the depth maps of every selected sample into shards (spec §4).

Per sample: :func:`laptnet_cli.depth.sample.sample_depth`; per shard: :mod:`laptnet_cli.depth.format`.
"""

from __future__ import annotations

import numpy as np

from laptnet_cli.depth.format import depth_header, shard_table
from laptnet_cli.depth.sample import LidarSettings, sample_depth
from laptnet_cli.errors import LaptnetError

# --- the stage: precompute-depth ---------------------------------------------------------------------
_WORKER: dict = {}


def _init_worker(dataroot, version, preprocessing, factors, lidar) -> None:
    """Worker set-up: reuse the dataset inherited through fork, else load it (spawn platforms)."""
    from laptnet_cli.runtime import worker_dataset

    dataset = worker_dataset(_WORKER.get("dataset"), dataroot, version)
    _WORKER.update(dataset=dataset, preprocessing=preprocessing, factors=factors, lidar=lidar)


def _work(token):
    w = _WORKER
    ds = w["dataset"]
    return sample_depth(ds, ds.sample(token), w["preprocessing"], w["factors"], w["lidar"])


def _check_samples(dataset, samples, preprocessing) -> None:
    """Fail before writing anything if a sample lacks a sensor or a camera has another image size."""
    from laptnet_cli.conventions import CAMERA_CHANNELS, LIDAR_CHANNEL

    want = tuple(preprocessing.image_size)
    for sample in samples:
        for channel in (LIDAR_CHANNEL,) + CAMERA_CHANNELS:
            token = sample.data.get(channel)
            if token is None:
                raise LaptnetError(
                    f"sample {sample.token} (scene {sample.scene_name}) has no {channel} key frame; "
                    "depth maps need LIDAR_TOP and all six cameras"
                )
            if channel != LIDAR_CHANNEL:
                sd = dataset.sample_data(token)
                if (sd.width, sd.height) != want:
                    raise LaptnetError(
                        f"sample_data {sd.token} ({channel}, scene {sample.scene_name}): image is {sd.width} x "
                        f"{sd.height} but other cameras are {want[0]} x {want[1]}; all cameras must share one image size"
                    )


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
    workers: int = 1,
    shard_size: int = 1000,
    shard_index: int = 0,
    num_shards: int = 1,
    overwrite: bool = False,
    progress: bool = True,
    console=None,
) -> dict:
    """Write the depth shards of every selected sample (spec §4) and, when all are done, the manifest.

    Resumable: shards finished by an earlier run with the same settings are kept. Returns a summary
    dict (samples, computed, seconds, coverage per factor and camera, manifest path or None).
    """
    import time

    from rich.console import Console

    from laptnet_cli.conventions import CAMERA_CHANNELS
    from laptnet_cli.preprocessing import DEFAULT_FINAL_DIM, ImagePreprocessing, check_factors
    from laptnet_cli.runtime import describe_load, load_dataset, process_pool, progress_bar, worker_died
    from laptnet_cli.shards import ShardWriter, check_run_options, plan_shards

    console = console or Console(stderr=True)
    final_dim = tuple(DEFAULT_FINAL_DIM if final_dim is None else final_dim)
    factors = check_factors(final_dim, factors)
    check_run_options(workers, shard_size, shard_index, num_shards, overwrite)
    start = time.perf_counter()

    dataset = load_dataset(dataroot, version, console, progress)
    samples = dataset.selected_samples(splits)
    first = samples[0]
    if CAMERA_CHANNELS[0] not in first.data:
        raise LaptnetError(f"sample {first.token} (scene {first.scene_name}) has no {CAMERA_CHANNELS[0]} key frame")
    cam0 = dataset.sample_data(first.data[CAMERA_CHANNELS[0]])
    preprocessing = ImagePreprocessing.lss_eval((cam0.width, cam0.height), final_dim, resize, crop)
    _check_samples(dataset, samples, preprocessing)

    tokens = [s.token for s in samples]
    plan = plan_shards(tokens, shard_size)
    header = depth_header(dataset, preprocessing, factors, lidar, splits)
    writer = ShardWriter(out, header, ".parquet", plan, overwrite=overwrite)
    pending = writer.pending(shard_index, num_shards)
    todo = [t for i in pending for t in plan[i]]

    n_cams = len(CAMERA_CHANNELS)
    covered = {d: np.zeros(n_cams, np.int64) for d in factors}
    points_sum = np.zeros(n_cams, np.int64)
    computed = 0
    init_args = (str(dataset.dataroot), dataset.version, preprocessing, factors, lidar)

    def results():
        from concurrent.futures.process import BrokenProcessPool

        _WORKER["dataset"] = dataset  # reused in-process, inherited by forked workers; spawned ones reload it
        try:
            if workers == 1 or len(todo) <= 1:
                _init_worker(*init_args)
                for token in todo:
                    yield _work(token)
                return
            with process_pool(min(workers, len(todo)), _init_worker, init_args) as pool:
                yield from pool.map(_work, todo, chunksize=max(1, min(16, len(todo) // (4 * workers))))
        except BrokenProcessPool:
            raise LaptnetError(worker_died(writer.out_dir)) from None
        finally:
            _WORKER.clear()

    with progress_bar("depth", console, progress) as bar:
        task = bar.add_task("depth", total=len(todo), rate="")
        t0 = time.perf_counter()
        stream = results()
        try:
            for i in pending:
                maps_list, counts_list = [], []
                for _ in plan[i]:
                    maps, counts = next(stream)
                    maps_list.append(maps)
                    counts_list.append(counts)
                    for d in factors:
                        covered[d] += (maps[d] > 0).reshape(n_cams, -1).sum(axis=1)
                    points_sum += counts
                    computed += 1
                    rate = computed / max(time.perf_counter() - t0, 1e-9)
                    bar.update(task, advance=1, rate=f"{rate:.1f} samples/s")
                writer.write_table(i, shard_table(plan[i], maps_list, counts_list, factors, CAMERA_CHANNELS))
        finally:
            stream.close()
    manifest = writer.finalize()
    seconds = time.perf_counter() - start
    coverage = {}
    for d in factors:
        cells = computed * (final_dim[0] // d) * (final_dim[1] // d)
        coverage[d] = (covered[d] / cells).tolist() if cells else [float("nan")] * n_cams
    summary = {
        "samples": len(tokens),
        "computed": computed,
        "kept": sum(len(plan[i]) for i in range(len(plan)) if i % num_shards == shard_index) - computed,
        "shards": len(plan),
        "seconds": seconds,
        "samples_per_second": computed / seconds if seconds > 0 else 0.0,
        "coverage": coverage,
        "mean_points": (points_sum / computed).tolist() if computed else [float("nan")] * n_cams,
        "manifest": str(manifest) if manifest else None,
        "preprocessing": preprocessing.to_dict(),
        "out": str(writer.out_dir),
        "load_seconds": dataset.load_seconds,
        "load": describe_load(dataset),
    }
    if progress:
        print_summary(summary, factors, console)
    return summary


def print_summary(summary: dict, factors, console) -> None:
    """Samples, time, and the fraction of feature cells that got a depth, per camera and factor."""
    from rich.table import Table

    from laptnet_cli.conventions import CAMERA_CHANNELS

    console.print(
        f"{summary['samples']} samples in {summary['shards']} shard(s): {summary['computed']} computed, "
        f"{summary['kept']} kept from an earlier run, {summary['seconds']:.1f} s "
        f"({summary['samples_per_second']:.1f} samples/s; {summary['load']})"
    )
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
        console.print(table)
    if summary["manifest"]:
        console.print(f"wrote {summary['manifest']}")
    else:
        console.print(f"{summary['out']}: shards of this job done; the manifest is written when every job has finished")
