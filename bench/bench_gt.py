"""Benchmark: ground-truth grids per sample (default five classes), against a straightforward baseline.

Measures only, asserts nothing. On one core, per sample:

- ``ours``: laptnet_cli.gt.targets.sample_grids: the map's STRtree query, one float64 transform of the
  candidates, and the exact vectorised scanline rasteriser for boxes and polygons alike; and
  batch_grids, several samples in one rasteriser pass, as gen-gt runs it.
- ``baseline``: for each map layer, clip *every* polygon of the layer to the grid's rectangle with
  shapely (a scan of the layer, no index), move the pieces into the grid frame, then test every
  cell centre with shapely ``covers``; boxes the same way (every centre against every footprint).
  Both follow the same cell-centre rule, so the bench also prints how many cells differ (0 expected).
- ``field``: the same samples by ``--raster-rule field`` (laptnet_cli.gt.field: LSS-style boxes, the
  devkit's get_map_mask redone with an STRtree), timed in the same run, and its ratio to ``ours``
  (the issue's bar: within 2x of the exact rule's samples/s).
- ``gen-gt``: the whole command on the whole dataset (tables, shards, checksums; one worker), both rules
  (each run twice, alternating; the second runs are reported).

Usage: ``python bench/bench_gt.py [--samples 200] [--baseline-samples 20]`` generates a small
synthetic dataset in a temporary folder (laptnet_cli.synth.generate_dataset); or pass
``--dataroot D --version V`` to use an existing nuScenes-format dataset.
"""

from __future__ import annotations

import argparse
import importlib
import os
import tempfile
import time
from pathlib import Path

import numpy as np
import shapely

from laptnet_cli.conventions import BOX_CLASSES, DEFAULT_CLASSES, GridConfig
from laptnet_cli.frames import global_from_grid
from laptnet_cli.gt.stage import GroundTruthStage, generate_gt
from laptnet_cli.gt.targets import batch_grids, box_footprints, sample_grids


def baseline_grids(ds, sample, classes, grid, layer_polygons):
    """Plain version: clip every layer polygon to the patch, transform, test all cell centres."""
    from laptnet_cli.geometry import transform_points

    global_from_bev = global_from_grid(ds, sample.token)
    xs, ys = grid.cell_centres()
    centres = shapely.points(*np.meshgrid(xs, ys, indexing="ij"))
    out = {}
    boxes = ds.annotations(sample.token)
    corners = box_footprints(boxes.translation, boxes.size, boxes.rotation, global_from_bev)
    for name in classes:
        if name in BOX_CLASSES:
            polys = [shapely.Polygon(c) for c, cat in zip(corners, boxes.category, strict=True)
                     if cat.startswith(BOX_CLASSES[name])]
        else:
            x0, x1, _ = grid.xbound
            y0, y1, _ = grid.ybound
            rect = np.array([[x0 - 1, y0 - 1, 0], [x1 + 1, y0 - 1, 0], [x1 + 1, y1 + 1, 0], [x0 - 1, y1 + 1, 0]])
            patch = shapely.Polygon(transform_points(global_from_bev, rect)[:, :2])
            rot, origin = global_from_bev[:2, :2], global_from_bev[:2, 3]
            polys = []
            for poly in layer_polygons[(sample.location, name)]:
                piece = poly.intersection(patch)
                if not piece.is_empty:
                    polys.append(shapely.transform(piece, lambda xy, origin=origin, rot=rot: (xy - origin) @ rot))
        grid_out = np.zeros((grid.H, grid.W), dtype=bool)
        for poly in polys:
            grid_out |= shapely.covers(poly, centres)
        out[name] = grid_out
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dataroot", help="An existing dataset (default: generate a synthetic one)")
    parser.add_argument("--version", default="v1.0-synth")
    parser.add_argument("--samples", type=int, default=200, help="samples timed for ours and for gen-gt")
    parser.add_argument("--baseline-samples", type=int, default=20, help="samples timed for the baseline (slow)")
    parser.add_argument("--scenes", type=int, default=4, help="scenes of the generated dataset")
    parser.add_argument("--samples-per-scene", type=int, default=25, help="samples per generated scene")
    parser.add_argument("--workers", type=int, default=1, help="workers for the end-to-end gen-gt run")
    args = parser.parse_args()

    from laptnet_cli.nuscenes import NuScenesDataset

    tmp = tempfile.TemporaryDirectory(prefix="bench_gt_")
    os.environ.setdefault("LAPTNET_CACHE_DIR", str(Path(tmp.name) / "cache"))
    if args.dataroot:
        dataroot = Path(args.dataroot)
    else:
        from laptnet_cli.synth import generate_dataset

        dataroot = Path(tmp.name) / "synth"
        t = time.perf_counter()
        generate_dataset(dataroot, version=args.version, scenes=args.scenes, samples_per_scene=args.samples_per_scene,
                         image_size=(160, 90), progress=False)
        print(f"generated a synthetic dataset ({args.scenes} x {args.samples_per_scene} samples) "
              f"in {time.perf_counter() - t:.1f} s")
    ds = NuScenesDataset(dataroot, args.version)
    samples = ds.samples()[: args.samples]
    grid, classes = GridConfig(), DEFAULT_CLASSES
    map_classes = [c for c in classes if c not in BOX_CLASSES]
    layer_polygons = {}
    for loc in sorted({s.location for s in samples}):
        for layer in map_classes:
            layer_polygons[(loc, layer)] = ds.map(loc).polygons(layer)  # also builds the STRtrees (not timed)
    n_boxes = np.mean([len(ds.annotations(s.token)) for s in samples])
    locations = {s.location for s in samples}
    n_polys = {layer: sum(len(layer_polygons[(loc, layer)]) for loc in locations) for layer in map_classes}
    print(f"{len(samples)} samples, {n_boxes:.1f} boxes per sample, map polygons per layer: {n_polys}; "
          f"grid {grid.H} x {grid.W}, classes {', '.join(classes)}")

    for rule in ("exact", "field"):  # warm-up (the field rule's layers as defined and their STRtrees)
        sample_grids(ds, samples[0], classes, grid, raster_rule=rule)
    t = time.perf_counter()
    ours = [sample_grids(ds, s, classes, grid) for s in samples]
    t_ours = (time.perf_counter() - t) / len(samples)
    t = time.perf_counter()
    for s in samples:
        sample_grids(ds, s, classes, grid, raster_rule="field")
    t_field = (time.perf_counter() - t) / len(samples)
    t = time.perf_counter()
    for k in range(0, len(samples), GroundTruthStage.batch):  # what gen-gt does
        batch_grids(ds, samples[k:k + GroundTruthStage.batch], classes, grid)
    t_batch = (time.perf_counter() - t) / len(samples)

    base_samples = samples[: args.baseline_samples]
    t = time.perf_counter()
    base = [baseline_grids(ds, s, classes, grid, layer_polygons) for s in base_samples]
    t_base = (time.perf_counter() - t) / len(base_samples)
    differ = sum(int((a[c] != b[c]).sum()) for a, b in zip(ours[: len(base)], base, strict=True) for c in classes)

    importlib.import_module("pyarrow.parquet")  # a one-off import, not part of the per-sample cost

    runs = {}
    for k, rule in enumerate(("exact", "field") * 2):  # each twice, alternating: the first runs pay one-off costs
        out = Path(tmp.name) / f"gt-{rule}-{k}"
        t = time.perf_counter()
        summary = generate_gt(dataroot, args.version, out, classes=classes, grid=grid, workers=args.workers,
                              shard_size=100, progress=False, raster_rule=rule)
        runs[rule] = (summary, time.perf_counter() - t, sum(p.stat().st_size for p in out.glob("part-*")))

    print(f"ours      {1e3 * t_ours:8.2f} ms/sample  {1 / t_ours:8.1f} samples/s  (one sample per call)")
    print(f"ours      {1e3 * t_batch:8.2f} ms/sample  {1 / t_batch:8.1f} samples/s  "
          f"(batches of {GroundTruthStage.batch}, as gen-gt)")
    print(f"baseline  {1e3 * t_base:8.2f} ms/sample  {1 / t_base:8.1f} samples/s  ({len(base_samples)} samples)")
    print(f"ratio     {t_base / t_ours:8.1f} x faster; cells that differ from the baseline: {differ}")
    print(f"field     {1e3 * t_field:8.2f} ms/sample  {1 / t_field:8.1f} samples/s  "
          f"(field / exact samples/s: {t_ours / t_field:.2f})")
    for rule, (summary, t_cmd, size) in runs.items():
        print(f"gen-gt {rule:5s} {summary['computed']} samples in {t_cmd:.2f} s (dataset load "
              f"{summary['load_seconds']:.2f} s): {summary['samples_per_second']:.1f} samples/s end to end, "
              f"{args.workers} worker(s); shards {size / 1e6:.2f} MB ({size / max(summary['computed'], 1) / 1e3:.1f} "
              "kB/sample)")
    rate = {rule: runs[rule][0]["samples_per_second"] for rule in runs}
    print(f"gen-gt field / exact samples/s: {rate['field'] / rate['exact']:.2f}")
    tmp.cleanup()


if __name__ == "__main__":
    main()
