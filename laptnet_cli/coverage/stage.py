"""``laptnet coverage``: where LiDAR-aided features can land at all, before any training (spec §6).

For every sample of a depth folder: the count of lifted feature cells (all six cameras) per grid
cell and factor, written as Parquet shards; and a table per class and factor of the fraction of
ground-truth cells that receive at least one lifted feature, over the dataset and by range band.
A GT cell no feature reaches can only be predicted by the decoder's spatial context, so this is
an upper bound on what the lift itself sees.

The lift is :func:`laptnet_cli.model.lift.lidar_lift_indices` on the inputs of
:meth:`SampleReader.lift_inputs`: the very function and inputs the model uses in training.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from laptnet_cli.coverage.counts import add_sums, lifted_counts, reached_manifest, shard_sums, zero_sums
from laptnet_cli.coverage.format import FORMAT
from laptnet_cli.errors import LaptnetError


def coverage(
    dataroot,
    version: str,
    depth_dir,
    gt_dir,
    out,
    zbound=(-10.0, 10.0),
    bands="0,20,35,50",
    shard_size: int = 1000,
    overwrite: bool = False,
    progress: bool = True,
    console=None,
) -> dict:
    """Write the count shards and manifest; print and return the covered fractions."""
    from rich.console import Console

    from laptnet_cli.batches.reader import SampleReader
    from laptnet_cli.depth.format import DepthMaps
    from laptnet_cli.eval.regions import parse_bands
    from laptnet_cli.gt.format import GroundTruth
    from laptnet_cli.outputs import check_output_folder
    from laptnet_cli.runtime import load_dataset
    from laptnet_cli.shards import ShardWriter, lock_output_folder, plan_shards, stage_header

    inputs = (("--dataroot", dataroot), ("--depth", depth_dir), ("--gt", gt_dir))
    check_output_folder(out, FORMAT, "--out", inputs, overwrite)  # before anything is read or written
    console = console or Console(stderr=True)
    zbound = tuple(float(z) for z in zbound)
    if len(zbound) != 2 or not zbound[0] < zbound[1]:
        raise LaptnetError(f"--zbound: expected MIN MAX with MIN < MAX, got {list(zbound)}")
    band_list = parse_bands(bands)
    gt, depth = GroundTruth.open(gt_dir), DepthMaps.open(depth_dir)
    from laptnet_cli.batches.inputs import check_same_dataset

    check_same_dataset(gt, depth)
    factors = tuple(int(d) for d in depth.manifest["downsample"])
    tokens = depth.sample_tokens()
    known = set(gt.tokens)
    absent = [t for t in tokens if t not in known]
    if absent:
        raise LaptnetError(
            f"{Path(gt_dir) / 'manifest.json'}: no ground truth for {len(absent)} samples of {depth.out}"
        )
    dataset = load_dataset(dataroot, version, console, progress)
    reader = SampleReader(dataset, gt.out, depth.out, gt.classes, factors, depth.preprocessing, gt.grid)
    grid = gt.grid
    header = {
        **stage_header(FORMAT, dataset, None),
        "grid": {**grid.to_dict(), "zbound": list(zbound)},
        "downsample": list(factors),
        "preprocessing": depth.manifest["preprocessing"],
        "lidar": depth.manifest["lidar"],
        "gt": str(gt.out),
        "depth": str(depth.out),
        "dtype": "uint16-le",
        "columns": ["sample_token"] + [f"count_{d}" for d in factors],
    }
    plan = plan_shards(tokens, shard_size)
    with lock_output_folder(out, FORMAT, inputs=inputs, overwrite=overwrite):
        writer = ShardWriter(out, header, ".parquet", plan, overwrite=overwrite)
        return _count(writer, plan, reader, gt, factors, grid, zbound, band_list, console, progress)


def _count(writer, plan, reader, gt, factors, grid, zbound, band_list, console, progress) -> dict:
    """The counting loop of :func:`coverage` (under the folder's lock)."""
    import pyarrow as pa

    from laptnet_cli.eval.regions import band_masks, band_name
    from laptnet_cli.runtime import progress_bar
    from laptnet_cli.shards import fixed_binary_column, string_column

    tokens = [t for keys in plan for t in keys]
    # (1 + bands, H*W) int64: the whole grid, then each range band. int64, not bool: np.einsum and
    # matmul on bool operands return a logical "any", not a count (issue 23).
    regions = np.concatenate([np.ones((1, grid.H, grid.W), bool), band_masks(grid, band_list)])
    regions = regions.reshape(len(regions), -1).astype(np.int64)
    sums = {}  # shard id -> (positives (n, 1 + bands), {d: reached (n, 1 + bands)}), int64
    start = time.perf_counter()
    done = 0
    with progress_bar("coverage", console, progress) as bar:
        task = bar.add_task("coverage", total=len(tokens), rate="")
        for i in writer.pending():
            counts = {d: [] for d in factors}
            sums[i] = zero_sums(len(gt.classes), len(regions), factors)
            for token in plan[i]:
                inputs, _, _ = reader.lift_inputs(token)
                grids = gt.grids(token)
                for d in factors:
                    counts[d].append(lifted_counts(inputs, d, grid, zbound).reshape(-1))
                add_sums(sums[i], np.stack([grids[c] for c in gt.classes]), {d: counts[d][-1] for d in factors},
                          regions)
                done += 1
                bar.update(task, advance=1, rate=f"{done / max(time.perf_counter() - start, 1e-9):.1f} samples/s")
            table = {"sample_token": string_column(plan[i])}
            for d in factors:
                table[f"count_{d}"] = fixed_binary_column(np.stack(counts[d]).astype("<u2"))
            writer.write_table(i, pa.table(table))
    # Shards kept from an earlier run: counted again from their files, so the figures (the manifest's
    # "reached" and the table) always cover every sample of the dataset.
    for i in range(len(plan)):
        if i not in sums and (writer.out_dir / writer.shard_name(i)).exists():
            sums[i] = shard_sums(writer.out_dir / writer.shard_name(i), gt, factors, grid, regions)
    n_cls, n_reg = len(gt.classes), len(regions)
    positives = sum((s[0] for s in sums.values()), np.zeros((n_cls, n_reg), np.int64))
    reached = {d: sum((s[1][d] for s in sums.values()), np.zeros((n_cls, n_reg), np.int64)) for d in factors}
    manifest = writer.finalize({"reached": reached_manifest(gt.classes, factors, positives, reached)})
    names = ["all"] + [band_name(b) for b in band_list]
    fractions = {
        d: {
            c: {
                names[k]: (int(reached[d][j, k]) / int(positives[j, k]) if positives[j, k] else None)
                for k in range(len(names))
            }
            for j, c in enumerate(gt.classes)
        }
        for d in factors
    }
    summary = {
        "samples": len(tokens),
        "counted": sum(len(plan[i]) for i in sums),
        "computed": done,
        "manifest": str(manifest) if manifest else None,
        "wrote_manifest": bool(manifest) and writer.wrote_manifest,
        "out": str(writer.out_dir),
        "fractions": fractions,
        "seconds": time.perf_counter() - start,
    }
    if progress:
        _print(summary, names, console)
    return summary


def _print(summary, names, console) -> None:
    from rich.table import Table

    if summary["counted"]:
        table = Table(title=f"GT cells reached by at least one lifted feature ({summary['counted']} samples)")
        table.add_column("factor")
        table.add_column("class")
        for name in names:
            table.add_column(name, justify="right")
        for d, per_class in summary["fractions"].items():
            for c, values in per_class.items():
                table.add_row(str(d), c, *["-" if v is None else f"{100 * v:.1f} %" for v in values.values()])
        console.print(table)
    console.print(
        f"{summary['samples']} samples, {summary['computed']} computed in {summary['seconds']:.1f} s"
        + (f"; wrote {summary['manifest']}" if summary["wrote_manifest"] else
           f"; {summary['out']} was already finished, nothing written" if summary["manifest"] else "")
    )
