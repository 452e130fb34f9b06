"""``laptnet gen-gt``: the ground truth of every selected sample into shards (spec §3).

Per sample: :func:`laptnet_cli.gt.targets.sample_grids`; per shard: :mod:`laptnet_cli.gt.format`.
"""

from __future__ import annotations

import numpy as np

from laptnet_cli.conventions import GridConfig
from laptnet_cli.errors import LaptnetError
from laptnet_cli.gt.format import (
    POPCOUNT,
    SHARD_FORMATS,
    encode_shard,
    manifest_header,
    meta_columns,
    meta_row,
    pack_grid,
    packed_bytes,
    shard_positives,
    write_shard,
)
from laptnet_cli.gt.targets import prepare_map_layers, sample_grids

# --- the gen-gt run: validation, shards, workers, summary -----------------------------------

_WORKER: dict = {}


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


def shard_arrays(dataset, tokens, classes, grid: GridConfig, min_visibility: int, tick=None) -> tuple:
    """Metadata columns and one packed uint8 (N, ceil(H*W/8)) array per class of some samples."""
    rows = []
    packed = {name: np.zeros((len(tokens), packed_bytes(grid)), dtype=np.uint8) for name in classes}
    for r, token in enumerate(tokens):
        sample = dataset.sample(token)
        rows.append(meta_row(sample))
        for name, value in sample_grids(dataset, sample, classes, grid, min_visibility).items():
            packed[name][r] = pack_grid(value)
        if tick is not None:
            tick()
    return meta_columns(rows), packed


def _write_shard(i: int) -> tuple:
    """Compute and write shard ``i``; returns (i, progress record, positive cells per class)."""
    writer, classes, grid, min_visibility, fmt = _WORKER["settings"]
    meta, packed = shard_arrays(_WORKER["dataset"], writer.plan[i], classes, grid, min_visibility, tick=_WORKER.get("tick"))
    record = write_shard(writer, i, encode_shard(meta, packed, classes, fmt), fmt)
    positives = [int(POPCOUNT[packed[name]].sum()) for name in classes]
    return i, record, positives


def _check_inputs(dataset, samples, classes) -> dict:
    """Fail before writing anything: LIDAR_TOP key frames, map files and layers. Returns repaired counts."""
    from laptnet_cli.conventions import LIDAR_CHANNEL

    for sample in samples:
        if LIDAR_CHANNEL not in sample.data:
            raise LaptnetError(f"sample {sample.token} (scene {sample.scene_name}) has no {LIDAR_CHANNEL} key frame; "
                               "the grid frame is its ego pose")
    return prepare_map_layers(dataset, samples, classes)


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
    header = manifest_header(dataset, splits, classes, grid, min_visibility, fmt)
    writer = ShardWriter(out, header, SHARD_FORMATS[fmt], plan, overwrite=overwrite)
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
