"""``laptnet eval``: dataset-level IoU per class, by scene condition and range band, for one or more
checkpoints in one run (spec §5, §7).

Each checkpoint's model runs once per sample (eval/predict.py, :func:`count_checkpoint`); every
(condition, band) row is counted from that one pass in one IoUCounts: per batch the per-sample counts
are added to the rows the sample's scene belongs to, so a sample in "Night, after rain" counts in the
night, rain and all rows alike. inputs.py checks what the command is given, report.py writes the result.
"""

from __future__ import annotations

from contextlib import ExitStack
from pathlib import Path

import numpy as np

from laptnet_cli.eval.inputs import EvalInputs, EvalOptions, condition_members, open_inputs
from laptnet_cli.eval.predict import count_checkpoint
from laptnet_cli.eval.predictions import PRED_SET_KIND, prediction_folder
from laptnet_cli.eval.report import (
    all_positive_iou,
    build_report,
    print_table,
    print_written,
    report_rows,
    row_sizes,
    warn_unmatched_conditions,
    write_report,
)


def evaluate(
    checkpoints,
    dataroot,
    version: str,
    gt_dir,
    depth_dir,
    split: str = "val",
    conditions=("all",),
    batch_size: int = 4,
    workers: int | None = None,
    device: str = "auto",
    precision: str = "auto",
    report=None,
    csv_path=None,
    save_predictions=None,
    distance_bands: str | None = None,
    progress: bool = True,
    console=None,
    on_error: str = "stop",
    overwrite: bool = False,
    summary: bool = True,
    threads: int | None = None,
    runtime: str = "torch",
) -> dict:
    """Evaluate checkpoints on ``split`` under each condition; write the report/CSV/predictions asked for.

    ``on_error="skip"``: a sample whose images cannot be read is left out of every row (and of the
    predictions) and listed in the report's ``skipped``; the default stops with its error.
    ``summary=False``: no table and no lines naming the outputs at the end (the demo prints its own).
    """
    from rich.console import Console

    from laptnet_cli.device import Dist, resolve_device
    from laptnet_cli.export.runtime import check_runtime
    from laptnet_cli.runtime import print_skipped

    console = console or Console(stderr=True)
    opts = EvalOptions(checkpoints, dataroot, version, gt_dir, depth_dir, split, conditions, batch_size, workers,
                       device, precision, report, csv_path, save_predictions, distance_bands, progress, on_error,
                       overwrite, threads, runtime)
    with ExitStack() as locks:
        inp = open_inputs(opts, console)
        in_split = inp.dataset.samples(None if split == "all" else [split])
        warn_unmatched_conditions(inp.conditions, condition_members(in_split, inp.conditions), f"split '{split}'",
                                  console)
        _lock_predictions(opts, inp, locks)
        dev = resolve_device(device, Dist())
        check_runtime(runtime, dev, precision)
        dropped = np.zeros(len(inp.samples), bool)  # samples whose images failed to load (--on-error skip)
        cells = inp.gt.grid.H * inp.gt.grid.W
        scene_names = [s.scene_name for s in inp.samples]
        rows, all_positive = [], None
        for k, (path, ckpt) in enumerate(inp.ckpts):
            counts = count_checkpoint(k, path, ckpt, inp, opts, dev, dropped, console)
            classes = tuple(ckpt["classes"])
            sizes = row_sizes(scene_names, inp.member & ~dropped[:, None])
            head = {"checkpoint": str(path), "model": ckpt.get("model", ckpt["model_config"].get("model"))}
            tail = {"step": int(ckpt["step"]), "encoder": ckpt["model_config"].get("encoder"),
                    "downsample": list(ckpt["downsample"])}
            rows += report_rows(head, tail, classes, inp.conditions, counts, sizes, inp.bands)
            if all_positive is None:
                all_positive = all_positive_iou(classes, inp.conditions, counts, sizes[0], cells)
        result = build_report(split, _header(opts, inp), inp.bands, rows, all_positive, inp.skipped)
        write_report(result, report, csv_path)
    if progress and summary:
        print_table(result, console)
        print_written(console, report, csv_path, save_predictions)
    if progress:
        print_skipped(inp.skipped, console, "the report" if report else "the report (--report)")
    return result


def _lock_predictions(opts: EvalOptions, inp: EvalInputs, locks: ExitStack) -> None:
    """One writing run per predictions folder (see OutputLock), held until the report is written."""
    if opts.save_predictions is None:
        return
    from laptnet_cli.gt.format import PRED_FORMAT
    from laptnet_cli.shards import lock_output_folder

    if len(inp.ckpts) > 1:
        from laptnet_cli.outputs import mark_folder
        from laptnet_cli.shards import OutputLock

        locks.enter_context(OutputLock(opts.save_predictions))  # checked already; its sub-folders are checked below
        mark_folder(opts.save_predictions, PRED_SET_KIND)
    for k, (_, ckpt) in enumerate(inp.ckpts):
        target = prediction_folder(opts.save_predictions, len(inp.ckpts), k, ckpt)
        locks.enter_context(lock_output_folder(target, PRED_FORMAT, option="--save-predictions", inputs=inp.inputs,
                                               overwrite=opts.overwrite))


def _header(opts: EvalOptions, inp: EvalInputs) -> dict:
    """The report's keys that say what was evaluated (spec §7)."""
    first = inp.ckpts[0][1]
    return {
        "dataset": {"dataroot": str(Path(opts.dataroot).resolve()), "version": opts.version},
        "gt": str(inp.gt.out.resolve()),
        "depth": str(inp.depth.out.resolve()) if inp.depth is not None else None,
        "raster_rule": inp.gt.manifest.get("raster_rule", "exact"),
        "grid": first["grid"],
        "preprocessing": first["preprocessing"],
    }
