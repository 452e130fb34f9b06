"""``laptnet coverage``: where LiDAR-aided features can land at all, before any training (spec §6).

For every sample of a depth folder: the count of lifted feature cells (all six cameras) per grid
cell and factor, written as Parquet shards; and a table per class and factor of the fraction of
ground-truth cells that receive at least one lifted feature, over the dataset and by range band.
A GT cell no feature reaches can only be predicted by the decoder's spatial context, so this is
an upper bound on what the lift itself sees.

The lift is :func:`laptnet_cli.model.lift.lidar_lift_indices` on the inputs of
:meth:`SampleReader.lift_inputs`: the very function and inputs the model uses in training. Per
sample :mod:`laptnet_cli.coverage.counts` (in a worker); the run itself (options, resume, workers,
job arrays, progress, manifest) is :func:`laptnet_cli.runtime.run_sharded_stage`.
"""

from __future__ import annotations

import numpy as np

from laptnet_cli.conventions import DEFAULT_ZBOUND
from laptnet_cli.coverage.counts import (
    add_sample,
    lifted_counts,
    merged,
    positives_and_reached,
    reached_counts,
    reached_manifest,
    shard_sums,
)
from laptnet_cli.coverage.format import FORMAT
from laptnet_cli.errors import LaptnetError
from laptnet_cli.runtime import RunOptions, ShardedStage, print_whole, run_sharded_stage


class CoverageStage(ShardedStage):
    """coverage for :func:`run_sharded_stage`: one sample of the depth folder -> its counts per factor
    and its GT cells (reached or not) per region and class, an IoUCounts per factor, summed per shard.

    Call :meth:`open_inputs` before the run (:func:`coverage` does, after the write rule's check)."""

    label = "coverage"
    kind = FORMAT

    def __init__(self, depth_dir, gt_dir, zbound=DEFAULT_ZBOUND, bands="0,20,35,50"):
        from laptnet_cli.regions import parse_bands

        self.zbound = tuple(float(z) for z in zbound)
        if len(self.zbound) != 2 or not self.zbound[0] < self.zbound[1]:
            raise LaptnetError(f"--zbound: expected MIN MAX with MIN < MAX, got {list(self.zbound)}")
        self.bands = parse_bands(bands)
        self.inputs = (("--depth", depth_dir), ("--gt", gt_dir))
        self.depth_dir, self.gt_dir = depth_dir, gt_dir
        self.tokens = None  # set by open_inputs
        self._gt = self._reader = None

    def __getstate__(self):
        state = dict(self.__dict__)
        state["_gt"] = state["_reader"] = None  # readers hold open shards: each process opens its own
        return state

    def open_inputs(self) -> None:
        """Open GT and depth (checksums verified) and check they fit together: before the dataset loads."""
        from laptnet_cli.batches.inputs import check_same_dataset
        from laptnet_cli.depth.format import DepthMaps
        from laptnet_cli.gt.format import GroundTruth

        gt, depth = GroundTruth.open(self.gt_dir), DepthMaps.open(self.depth_dir)
        check_same_dataset(gt, depth)
        self.tokens = depth.tokens
        gt.require(self.tokens, f"samples of {depth.out}", what="ground truth")
        self.factors = tuple(int(d) for d in depth.manifest["downsample"])
        self.classes, self.grid, self.preprocessing = gt.classes, gt.grid, depth.preprocessing
        self.gt_out, self.depth_out = gt.out, depth.out
        self.depth_blocks = {key: depth.manifest[key] for key in ("preprocessing", "lidar")}
        self._gt = gt

    def select(self, dataset, splits) -> list:
        if self.tokens is None:
            self.open_inputs()
        return [dataset.sample(token) for token in self.tokens]  # the depth folder's samples, in its order

    def prepare(self, dataset, samples, splits) -> dict:
        import laptnet_cli.model.lift  # noqa: F401  torch (4 s): imported once, before the clock and before workers fork
        from laptnet_cli.regions import band_masks
        from laptnet_cli.shards import stage_header

        grid = self.grid
        # bool (1 + bands, H, W): the whole grid, then each range band
        self.regions = np.concatenate([np.ones((1, grid.H, grid.W), bool), band_masks(grid, self.bands)])
        self.sums = {}  # shard id -> ({d: IoUCounts of pred = count_<d> > 0, true = GT}, samples)
        return {
            **stage_header(FORMAT, dataset, None),
            "grid": {**grid.to_dict(), "zbound": list(self.zbound)},
            "downsample": list(self.factors),
            **self.depth_blocks,
            "gt": str(self.gt_out),
            "depth": str(self.depth_out),
            "dtype": "uint16-le",
            "columns": ["sample_token"] + [f"count_{d}" for d in self.factors],
        }

    def _ground_truth(self):
        """This process's GT reader (the parent's verified one; a worker's own, opened on first use)."""
        from laptnet_cli.gt.format import GroundTruth

        if self._gt is None:
            self._gt = GroundTruth.open(self.gt_out, verify=False)
        return self._gt

    def _sample_reader(self, dataset):
        from laptnet_cli.batches.reader import SampleReader

        if self._reader is None or self._reader.dataset is not dataset:
            self._reader = SampleReader(dataset, self.gt_out, self.depth_out, self.classes, self.factors,
                                        self.preprocessing, self.grid)
        return self._reader

    def compute(self, dataset, token: str) -> tuple:
        """``({d: uint16 (H*W,)} counts, {d: IoUCounts} of this sample)``."""
        inputs, _, _ = self._sample_reader(dataset).lift_inputs(token)
        counts = {d: lifted_counts(inputs, d, self.grid, self.zbound).reshape(-1) for d in self.factors}
        grids = self._ground_truth().grids(token)
        acc = reached_counts(len(self.classes), len(self.regions), self.factors)
        add_sample(acc, np.stack([grids[c] for c in self.classes]), counts, self.regions)
        return counts, acc

    def write_shard(self, writer, i: int, tokens: list, results: list, skipped=None) -> None:
        import pyarrow as pa

        from laptnet_cli.shards import fixed_binary_column, string_column

        cells = self.grid.H * self.grid.W
        table = {"sample_token": string_column(tokens)}
        for d in self.factors:
            rows = np.stack([c[d] for c, _ in results]) if results else np.zeros((0, cells), "<u2")
            table[f"count_{d}"] = fixed_binary_column(rows.astype("<u2"))
        writer.write_table(i, pa.table(table), **({"skipped": skipped} if skipped else {}))
        self.sums[i] = (self._merged(acc for _, acc in results), len(results))

    def _count_file(self, writer, i: int) -> None:
        self.sums[i] = shard_sums(writer.out_dir / writer.shard_name(i), self._ground_truth(), self.factors,
                                  self.grid, self.regions)

    def count_kept(self, writer, i: int) -> None:
        self._count_file(writer, i)  # kept shards are counted again from their files

    def manifest_extra(self, writer) -> dict:
        # Every shard is finished: those of other jobs (and earlier runs) are counted from their files,
        # so "reached" (and the table) cover every sample of the folder.
        for i in range(len(writer.plan)):
            if i not in self.sums:
                self._count_file(writer, i)
        positives, reached = positives_and_reached(self._merged(acc for acc, _ in self.sums.values()), self.factors)
        return {"reached": reached_manifest(self.classes, self.factors, positives, reached)}

    def _merged(self, parts) -> dict:
        return merged(parts, len(self.classes), len(self.regions), self.factors)

    def summary(self, run: dict) -> dict:
        """``fractions[d][class][region]``: over the shards counted (every shard once the manifest is written)."""
        from laptnet_cli.regions import band_name

        positives, reached = positives_and_reached(self._merged(acc for acc, _ in self.sums.values()), self.factors)
        names = ["all"] + [band_name(b) for b in self.bands]
        fractions = {
            d: {
                c: {names[k]: (int(reached[d][j, k]) / int(positives[j, k]) if positives[j, k] else None)
                    for k in range(len(names))}
                for j, c in enumerate(self.classes)
            }
            for d in self.factors
        }
        return {"counted": sum(n for _, n in self.sums.values()), "regions": names, "fractions": fractions}

    def print_details(self, summary: dict, console) -> None:
        print_table(summary, console)


def coverage(
    dataroot,
    version: str,
    depth_dir,
    gt_dir,
    out,
    zbound=DEFAULT_ZBOUND,
    bands="0,20,35,50",
    **run,
) -> dict:
    """Write the count shards and, when all are done, the manifest; print and return the covered fractions.

    Resumable, and splits across a job array like gen-gt. ``on_error="skip"`` leaves out a sample
    whose depth maps, GT or camera geometry cannot be read (its row is absent; the manifest's
    ``skipped`` names it). Returns a summary dict (samples, computed, kept, counted, fractions, ...). ``run``:
    the options of every sharded stage (:class:`~laptnet_cli.runtime.RunOptions`).
    """
    from laptnet_cli.outputs import check_output_folder

    stage = CoverageStage(depth_dir, gt_dir, zbound, bands)
    run = RunOptions(**run).check()
    check_output_folder(out, FORMAT, "--out", (("--dataroot", dataroot),) + stage.inputs, run.overwrite)
    stage.open_inputs()  # after the write rule, before the tables load
    return run_sharded_stage(stage, dataroot, version, out, run=run)


def print_table(summary, console) -> None:
    """Per factor and class, the GT cells reached over all GT cells, whole grid and range bands."""
    from rich.table import Table

    if summary["counted"]:
        table = Table(title=f"GT cells reached by at least one lifted feature ({summary['counted']} samples)")
        table.add_column("factor")
        table.add_column("class")
        for name in summary["regions"]:
            table.add_column(name, justify="right")
        for d, per_class in summary["fractions"].items():
            for c, values in per_class.items():
                table.add_row(str(d), c, *["-" if v is None else f"{100 * v:.1f} %" for v in values.values()])
        print_whole(console, table)
