"""``laptnet gen-gt``: the ground truth of every selected sample into shards (spec §3).

Per sample :func:`laptnet_cli.gt.targets.sample_grids` (in a worker), per shard
:mod:`laptnet_cli.gt.format`; the run itself (options, resume, workers, progress, manifest) is
:func:`laptnet_cli.runtime.run_sharded_stage`.
"""

from __future__ import annotations

import math
import sys

import numpy as np

from laptnet_cli.conventions import (
    DEFAULT_CLASSES,
    DEFAULT_LINE_WIDTH,
    LIDAR_CHANNEL,
    MAP_LINE_LAYERS,
    RASTER_RULES,
    GridConfig,
    class_definitions,
)
from laptnet_cli.errors import LaptnetError
from laptnet_cli.gt.field import check_grid
from laptnet_cli.gt.format import (
    GT_FORMAT,
    SHARD_FORMATS,
    encode_shard,
    manifest_header,
    meta_columns,
    meta_row,
    packed_bytes,
    packed_positives,
    shard_positives,
    write_shard,
)
from laptnet_cli.gt.targets import batch_grids, map_layers_of, prepare_map_layers, visibility_classes
from laptnet_cli.runtime import RunOptions, ShardedStage, print_whole, run_sharded_stage


class GroundTruthStage(ShardedStage):
    """gen-gt for :func:`run_sharded_stage`: one sample -> its metadata row and packed grids."""

    label = "gen-gt"
    kind = GT_FORMAT

    def __init__(self, classes, grid: GridConfig, min_visibility: int, fmt: str, shard_size: int,
                 raster_rule: str = "exact", line_width: float = DEFAULT_LINE_WIDTH):
        self.definitions = class_definitions(DEFAULT_CLASSES if classes is None else classes)
        self.classes = tuple(self.definitions)
        try:
            line_width = float(line_width)
        except (TypeError, ValueError):
            raise LaptnetError(f"--line-width: expected metres > 0, got {line_width!r}") from None
        if not (math.isfinite(line_width) and line_width > 0):
            raise LaptnetError(f"--line-width: expected metres > 0, got {line_width!r}")
        self.line_width = line_width
        self.has_lines = any(layer in MAP_LINE_LAYERS for layer in map_layers_of(self.definitions))
        if raster_rule not in RASTER_RULES:
            raise LaptnetError(f"--raster-rule: expected exact or field, got '{raster_rule}'")
        if raster_rule == "field":
            check_grid(grid)
        self.raster_rule = raster_rule
        if fmt not in SHARD_FORMATS:
            raise LaptnetError(f"--format: expected parquet or npz, got '{fmt}'")
        if int(min_visibility) != min_visibility or min_visibility < 0:
            raise LaptnetError(f"--min-visibility: expected a whole number >= 0, got {min_visibility}")
        self.visibility = visibility_classes(self.classes, self.definitions)  # a uint8 column per box class (spec §3)
        row_bytes = grid.H * grid.W if self.visibility else packed_bytes(grid)
        if fmt == "parquet" and shard_size * row_bytes >= 2**31:
            raise LaptnetError(f"--shard-size: {shard_size} rows of a {grid.H} x {grid.W} grid exceed 2 GiB per "
                               "Parquet binary column; use a smaller --shard-size")
        self.grid, self.min_visibility, self.fmt = grid, int(min_visibility), fmt
        self.extension = SHARD_FORMATS[fmt]

    def prepare(self, dataset, samples, splits) -> dict:
        dataset.require_key_frames(samples, (LIDAR_CHANNEL,), "the grid frame is its ego pose")
        # before workers fork
        self.repaired, records = prepare_map_layers(dataset, samples, self.definitions, self.raster_rule)
        self.empty_layers = [layer for layer, n in records.items() if n == 0]
        self.locations = sorted({s.location for s in samples})
        for layer in self.empty_layers:  # said before any work, whatever --no-progress
            names = [name for name, d in self.definitions.items() if d["kind"] == "map" and layer in d["layers"]]
            print(f"warning: map layer '{layer}' has no record in the maps of {', '.join(self.locations)}; class "
                  f"{', '.join(names)} gets nothing from it (all cells 0 if that is all it is made of), which pulls "
                  "a mean IoU down", file=sys.stderr)
        dataset.category_names()  # derived once here, inherited by forked workers
        self.positives = np.zeros(len(self.classes), dtype=np.int64)
        # The key only for the field rule: exact outputs stay byte-identical; readers take a missing key as exact.
        extra = {"raster_rule": self.raster_rule} if self.raster_rule != "exact" else {}
        extra["class_definitions"] = self.definitions
        if self.has_lines and self.raster_rule == "exact":  # the field rule's lines are 2 px, whatever the width
            extra["line_width"] = self.line_width
        return manifest_header(dataset, splits, self.classes, self.grid, self.min_visibility, self.fmt, extra=extra,
                               visibility=self.visibility)

    #: Samples rasterised together (see :func:`laptnet_cli.gt.targets.batch_grids`): per sample, in
    #: process, 0.44 ms at 16, 0.39 at 32, 0.35 at 64, 0.34 at 120 (2026-12-18); the shards are the
    #: same for any value.
    batch = 64

    def compute(self, dataset, token: str) -> tuple:
        return self.compute_batch(dataset, [token])[0]

    def compute_batch(self, dataset, tokens: list) -> list:
        """Per sample: its metadata row, its packed grid per class, its positive cells per class and its
        visibility levels per box class (uint8 H*W)."""
        samples = [dataset.sample(token) for token in tokens]
        packed, vis = batch_grids(dataset, samples, self.classes, self.grid, self.min_visibility, self.raster_rule,
                                  packed=True, visibility=True, definitions=self.definitions,
                                  line_width=self.line_width)  # (B, C, nbytes), (B, V, H, W)
        positives = packed_positives(packed)  # (B, C)
        vis = vis.reshape(len(samples), len(self.visibility), self.grid.H * self.grid.W)
        return [(meta_row(sample), dict(zip(self.classes, packed[k], strict=True)), positives[k],
                 dict(zip(self.visibility, vis[k], strict=True))) for k, sample in enumerate(samples)]

    def write_shard(self, writer, i: int, tokens: list, results: list, skipped=None) -> None:
        meta = meta_columns(row[0] for row in results)
        packed = {name: np.stack([row[1][name] for row in results]) if results else
                  np.zeros((0, packed_bytes(self.grid)), dtype=np.uint8) for name in self.classes}
        vis = {name: np.stack([row[3][name] for row in results]) if results else
               np.zeros((0, self.grid.H * self.grid.W), dtype=np.uint8) for name in self.visibility}
        write_shard(writer, i, encode_shard(meta, packed, self.classes, self.fmt, vis), self.fmt, skipped=skipped)

    def count(self, result) -> None:
        self.positives += result[2]

    def count_kept(self, writer, i: int) -> None:
        # Kept shards count towards the class fractions too: popcount of their packed bytes.
        path = writer.out_dir / writer.shard_name(i)
        self.positives += shard_positives(path, self.classes, packed_bytes(self.grid))

    def summary(self, run: dict) -> dict:
        cells = run["job_samples"] * self.grid.H * self.grid.W
        return {
            "positive_fraction": {name: (float(self.positives[k]) / cells if cells else float("nan"))
                                  for k, name in enumerate(self.classes)},
            "repaired_polygons": self.repaired,
            "raster_rule": self.raster_rule,
            "empty_layers": {layer: [name for name, d in self.definitions.items()
                                     if d["kind"] == "map" and layer in d["layers"]] for layer in self.empty_layers},
            "locations": self.locations,
        }

    def print_details(self, summary: dict, console) -> None:
        print_details(summary, console)


def generate_gt(
    dataroot,
    version: str,
    out,
    splits=None,
    classes=None,
    grid: GridConfig = GridConfig(),
    min_visibility: int = 0,
    fmt: str = "parquet",
    raster_rule: str = "exact",
    line_width: float = DEFAULT_LINE_WIDTH,
    **run,
) -> dict:
    """Write the GT shards of every selected sample (spec §3) and, when all are done, the manifest.

    ``raster_rule``: ``exact`` (spec §2, :mod:`laptnet_cli.gt.raster`) or ``field`` (the labels of
    Lift-Splat-Shoot and the literature, :mod:`laptnet_cli.gt.field`; recorded in the manifest).
    ``classes``: ``--classes`` items (names, ``NAME=A+B`` unions, the ``bevfusion`` preset; see
    :func:`laptnet_cli.conventions.class_definitions`); ``line_width``: metres, for line layers.
    Resumable: shards finished by an earlier run with the same settings (and checksums) are kept.
    Returns a summary dict (samples, computed, kept, seconds, positive fraction per class, ...). ``run``: the
    options of every sharded stage (:class:`~laptnet_cli.runtime.RunOptions`: workers, shard_size, ...).
    """
    run = RunOptions(**run)
    stage = GroundTruthStage(classes, grid, min_visibility, fmt, run.shard_size, raster_rule, line_width)
    return run_sharded_stage(stage, dataroot, version, out, splits=splits, run=run)


def print_details(summary: dict, console) -> None:
    """Per-class positive-cell fraction and repaired polygons."""
    from rich.table import Table

    rule = summary.get("raster_rule", "exact")
    table = Table(title="positive cells per class (samples of this job" + (", field rule)" if rule == "field" else ")"))
    table.add_column("class")
    table.add_column("fraction", justify="right")
    for name, frac in summary["positive_fraction"].items():
        table.add_row(name, f"{100 * frac:.2f} %")
    print_whole(console, table)
    if summary["repaired_polygons"]:
        repaired = summary["repaired_polygons"]
        parts = ", ".join(f"{layer}: {n}" for layer, n in repaired.items() if n) or "none"
        if summary.get("raster_rule", "exact") == "exact":
            console.print(f"map polygons repaired with make_valid (all locations of this job): {parts}")
        else:
            console.print(f"invalid map polygons, skipped as the devkit does but in drivable_area (all locations "
                          f"of this job): {parts}")
