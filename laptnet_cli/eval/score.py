"""``laptnet score``: the eval report (spec §7) of two folders in the GT format, without a model.

``--gt`` is a gen-gt folder (``laptnet-gt``); ``--pred`` the predictions of ``eval --save-predictions``
(``laptnet-pred``), a GT folder of another rule (``gen-gt --raster-rule field``) or grids another tool
wrote in that format. Every sample of PRED (of ``--split`` when given) is scored against its GT row:
one row per ``--condition`` as eval, intersections and unions per class and range band counted in one
:class:`~laptnet_cli.iou.IoUCounts`. On eval's own predictions the rows' counts equal eval's.

Streams: one PRED shard (packed) and one GT shard are held at a time, and grids are unpacked
:data:`CHUNK` samples at a time. Imports no torch.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from laptnet_cli.errors import LaptnetError
from laptnet_cli.shards import missing_samples

#: Samples unpacked and counted at a time.
CHUNK = 64


def score(gt_dir, pred_dir, dataroot, version: str, split: str = "all", conditions=("all",),
          distance_bands: str | None = None, report=None, csv_path=None, progress: bool = True, console=None,
          thresholds=None, min_visibility=(0,)) -> dict:
    """Score ``pred_dir`` against ``gt_dir`` per condition (and band); write the report/CSV asked for.
    ``thresholds`` (``--thresholds``): the sweep, from a probability folder (``eval --probabilities``);
    ``min_visibility`` (``--min-visibility``): one set of rows per K, box cells below K left out."""
    from rich.console import Console

    from laptnet_cli.eval.format import (
        all_positive_levels,
        build_report,
        check_report_files,
        report_rows,
        row_sizes,
        write_report,
    )
    from laptnet_cli.eval.inputs import check_conditions, condition_members
    from laptnet_cli.eval.protocols import parse_min_visibility
    from laptnet_cli.eval.table import print_table, print_written, warn_unmatched_conditions
    from laptnet_cli.eval.thresholds import parse_thresholds, sweep
    from laptnet_cli.regions import band_masks, parse_bands
    from laptnet_cli.runtime import load_dataset, progress_bar

    console = console or Console(stderr=True)
    check_report_files(report, csv_path, (("--gt", gt_dir), ("--pred", pred_dir), ("--dataroot", dataroot)))
    conditions = check_conditions(conditions)
    bands = parse_bands(distance_bands)
    thresholds = parse_thresholds(thresholds)
    min_visibility = parse_min_visibility(min_visibility)
    gt, pred, classes = open_pair(gt_dir, pred_dir)
    if any(min_visibility):
        gt.require_visibility("--min-visibility")
    if thresholds and not pred.probabilities:
        raise LaptnetError(f"--thresholds: --pred {pred_dir} holds binary grids ({pred.packing}); a threshold sweep "
                           "needs probabilities (eval --save-predictions DIR --probabilities)")
    dataset = load_dataset(dataroot, version, console, progress)
    samples = scored_samples(dataset, gt, pred, split)
    member = condition_members(samples, conditions)
    warn_unmatched_conditions(conditions, member, f"--pred's samples of split '{split}'", console)
    regions = np.concatenate([np.ones((1, gt.grid.H, gt.grid.W), bool), band_masks(gt.grid, bands)])
    with progress_bar("score", console, progress) as bar:
        task = bar.add_task("score", total=len(samples), rate="")
        counts, tcounts = count_pairs(gt, pred, classes, {s.token: m for s, m in zip(samples, member, strict=True)},
                                      regions, lambda n: bar.update(task, advance=n), bool(thresholds),
                                      min_visibility)
    sizes = row_sizes([s.scene_name for s in samples], member)
    manifest = pred.manifest
    head = {"checkpoint": str(manifest.get("checkpoint") or pred.out.resolve()),
            "model": str(manifest.get("model") or "predictions")}
    tail = {"step": manifest["step"]} if isinstance(manifest.get("step"), int) else {}
    header = {
        "dataset": {"dataroot": str(Path(dataroot).resolve()), "version": version},
        "gt": str(gt.out.resolve()),
        "pred": str(pred.out.resolve()),
        "pred_format": pred.format,
        "pred_packing": pred.packing,
        "raster_rule": gt.raster_rule,
        "pred_raster_rule": pred.raster_rule,
        "grid": gt.grid.to_dict(),
    }
    dropped_cameras = manifest.get("dropped_cameras") or []  # predictions of eval --drop-cameras
    rows = []
    for level, c, t in zip(min_visibility, counts, tcounts, strict=True):
        keys = {"min_visibility": level, "dropped_cameras": list(dropped_cameras)}
        rows += report_rows(head, tail, classes, conditions, c, sizes, bands, sweep(thresholds, t), keys)
    cells = gt.grid.H * gt.grid.W
    all_positive, masked = all_positive_levels(classes, conditions, counts, min_visibility, sizes[0], cells)
    result = build_report(split, header, bands, rows, all_positive, thresholds=thresholds, all_positive_masked=masked)
    write_report(result, report, csv_path)
    if progress:
        print_table(result, console)
        print_written(console, report, csv_path)
    return result


def open_pair(gt_dir, pred_dir) -> tuple:
    """``(gt, pred, classes)``: both folders opened and verified; the classes scored are PRED's, each of
    which GT must hold, on the same grid. Anything else is a one-line LaptnetError."""
    from laptnet_cli.gt.format import FORMATS, GT_FORMAT, PRED_FORMAT, GroundTruth

    gt = GroundTruth.open(gt_dir, expected_format=GT_FORMAT)
    where = Path(pred_dir) / "manifest.json"
    try:
        found = json.loads(where.read_bytes()).get("format") if where.is_file() else PRED_FORMAT
    except (ValueError, OSError, AttributeError):
        found = PRED_FORMAT  # GroundTruth.open says what is wrong with it
    if found not in FORMATS:
        raise LaptnetError(f"--pred {pred_dir}: a '{found}' folder; expected predictions ({PRED_FORMAT}, "
                           f"eval --save-predictions) or ground truth ({GT_FORMAT})")
    pred = GroundTruth.open(pred_dir, expected_format=found)
    if pred.grid.to_dict() != gt.grid.to_dict():
        raise LaptnetError(f"--pred {pred_dir}: grid {pred.grid.to_dict()} differs from --gt {gt_dir}'s "
                           f"{gt.grid.to_dict()}")
    missing = [c for c in pred.classes if c not in gt.classes]
    if missing:
        raise LaptnetError(f"--pred {pred_dir}: class(es) {', '.join(missing)} not in --gt {gt_dir} (it holds "
                           f"{', '.join(gt.classes)})")
    for key in ("version", "dataroot"):
        mine, theirs = (m.get("dataset") or {} for m in (pred.manifest, gt.manifest))
        if mine.get(key) and theirs.get(key) and mine[key] != theirs[key]:
            raise LaptnetError(f"--pred {pred_dir}: made from dataset {key} '{mine[key]}', --gt {gt_dir} from "
                               f"'{theirs[key]}'")
    return gt, pred, tuple(pred.classes)


def scored_samples(dataset, gt, pred, split: str) -> list:
    """The dataset's samples that PRED holds (of ``split`` unless "all"), in dataset order; PRED's samples
    must be unique, in GT and in the dataset."""
    tokens = pred.tokens
    if not tokens:
        raise LaptnetError(f"--pred {pred.out}: holds no samples")
    if len(set(tokens)) != len(tokens):
        raise LaptnetError(f"--pred {pred.out}: {len(tokens) - len(set(tokens))} sample(s) appear in more than "
                           "one row")
    of = f"samples of --pred {pred.out}"
    gt.require(tokens, of, advice="run gen-gt on the dataset and split the predictions came from")
    known = {s.token for s in dataset.samples()}
    absent = [t for t in tokens if t not in known]
    if absent:
        raise missing_samples(dataset.version_dir / "sample.json", "sample record", absent, len(tokens), of,
                              advice="--dataroot/--version must be the dataset the predictions came from")
    held = set(tokens)
    samples = [s for s in dataset.samples(None if split == "all" else [split]) if s.token in held]
    if not samples:
        raise LaptnetError(f"--split: none of the {len(tokens)} samples of --pred {pred.out} is in split '{split}'")
    return samples


def count_pairs(gt, pred, classes, rows_of: dict, regions: np.ndarray, advance=None, levels: bool = False,
                min_visibility=(0,)):
    """``(counts, tcounts)``, lists over ``min_visibility`` (the ``--min-visibility`` values, eval/protocols.py):
    IoUCounts (rows, regions, classes) of PRED against GT over the samples of ``rows_of`` (token -> 0/1 row
    membership) with K's ignore mask, PRED shard by shard, a probability folder's grids being its default
    decision (q >= 128: logit > 0); with ``levels``, the ThresholdCounts of its q (else None). ``advance(n)``
    after each chunk of n samples."""
    from laptnet_cli.eval.protocols import box_flags, ignore_mask
    from laptnet_cli.eval.thresholds import ThresholdCounts
    from laptnet_cli.iou import IoUCounts

    rows = len(next(iter(rows_of.values()))) if rows_of else 1
    counts = [IoUCounts(rows, len(regions), len(classes)) for _ in min_visibility]
    tcounts = [ThresholdCounts(rows, len(regions), len(classes)) if levels else None for _ in min_visibility]
    boxes = box_flags(classes, gt)
    zeros = np.zeros((gt.grid.H, gt.grid.W), np.uint8)
    for shard_tokens, data in pred.shards():  # PRED shard by shard; GT through its reader (one shard kept)
        wanted = [r for r, t in enumerate(shard_tokens) if t in rows_of]
        for lo in range(0, len(wanted), CHUNK):
            chunk = wanted[lo : lo + CHUNK]
            tokens = [shard_tokens[r] for r in chunk]
            p = np.stack([pred.decode(data["packed"][c][chunk]) for c in classes], axis=1)  # bool (B, C, H, W)
            grids = [gt.grids(t) for t in tokens]
            true = np.stack([np.stack([g[c] for g in grids]) for c in classes], axis=1)  # bool (B, C, H, W)
            levels_of = [gt.visibility(t) if any(min_visibility) else {} for t in tokens]
            vis = np.stack([np.stack([v.get(c, zeros) for c in classes]) for v in levels_of])  # uint8 (B, C, H, W)
            member = np.array([rows_of[token] for token in tokens], np.int64)
            q = np.stack([pred.decode_levels(data["packed"][c][chunk]) for c in classes], axis=1) if levels else None
            for k, c, t in zip(min_visibility, counts, tcounts, strict=True):
                ignore = ignore_mask(true, vis, boxes, k)
                c.add(p, true, member, regions, ignore)
                if t is not None:
                    t.add(q, true, member, regions, ignore)
            if advance is not None:
                advance(len(chunk))
    return counts, tcounts
