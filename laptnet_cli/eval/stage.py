"""``laptnet eval``: dataset-level IoU per class, by scene condition and range band, for one or more
checkpoints in one run (spec §5, §7).

Each checkpoint's model runs once per sample (eval/predict.py, :func:`count_checkpoint`); every
(condition, band) row is counted from that one pass in one IoUCounts: per batch the per-sample counts
are added to the rows the sample's scene belongs to, so a sample in "Night, after rain" counts in the
night, rain and all rows alike. inputs.py checks what the command is given, format.py writes the result,
table.py prints it.
"""

from __future__ import annotations

from contextlib import ExitStack
from pathlib import Path

import numpy as np

from laptnet_cli.eval.format import (
    all_positive_levels,
    build_report,
    checkpoint_choice,
    report_rows,
    row_sizes,
    write_report,
)
from laptnet_cli.eval.inputs import EvalInputs, EvalOptions, condition_members, open_inputs
from laptnet_cli.eval.predict import count_checkpoint
from laptnet_cli.eval.predictions import PRED_SET_KIND, prediction_folder
from laptnet_cli.eval.table import print_table, print_written, warn_unmatched_conditions
from laptnet_cli.eval.thresholds import sweep


def evaluate(opts: EvalOptions, console=None, summary: bool = True) -> dict:
    """Evaluate ``opts.checkpoints`` on ``opts.split`` under each condition; write the report/CSV/predictions
    asked for (:class:`~laptnet_cli.eval.inputs.EvalOptions`). ``summary=False``: no table and no lines naming
    the outputs at the end (the demo prints its own)."""
    from rich.console import Console

    from laptnet_cli.device import Dist, resolve_device
    from laptnet_cli.export.runtime import check_runtime
    from laptnet_cli.runtime import print_skipped

    console = console or Console(stderr=True)
    split, report, csv_path, progress = opts.split, opts.report, opts.csv_path, opts.progress
    with ExitStack() as locks:
        inp = open_inputs(opts, console)
        in_split = inp.dataset.samples(None if split == "all" else [split])
        warn_unmatched_conditions(inp.conditions, condition_members(in_split, inp.conditions), f"split '{split}'",
                                  console)
        _lock_predictions(opts, inp, locks)
        dev = resolve_device(opts.device, Dist())
        check_runtime(opts.runtime, dev, opts.precision)
        dropped = np.zeros(len(inp.samples), bool)  # samples whose images failed to load (--on-error skip)
        cells = inp.gt.grid.H * inp.gt.grid.W
        scene_names = [s.scene_name for s in inp.samples]
        rows, all_positive, masked = [], None, None
        for k, (path, ckpt) in enumerate(inp.ckpts):
            for blank in inp.drop_cameras:  # one pass of the model per set of failed cameras
                counts, tcounts = count_checkpoint(k, path, ckpt, inp, opts, dev, dropped, console, blank)
                classes = tuple(ckpt["classes"])
                sizes = row_sizes(scene_names, inp.member & ~dropped[:, None])
                head = {"checkpoint": str(path), "model": ckpt.get("model", ckpt["model_config"].get("model"))}
                tail = {"step": int(ckpt["step"]), "checkpoint_file": Path(path).name,
                        "chosen": checkpoint_choice(path, ckpt),  # which file, and on what it was chosen
                        "encoder": ckpt["model_config"].get("encoder"), "downsample": list(ckpt["downsample"])}
                for level, c, t in zip(inp.min_visibility, counts, tcounts, strict=True):
                    keys = {"min_visibility": level, "dropped_cameras": list(blank)}
                    rows += report_rows(head, tail, classes, inp.conditions, c, sizes, inp.bands,
                                        sweep(inp.thresholds, t), keys)
                if all_positive is None:
                    all_positive, masked = all_positive_levels(classes, inp.conditions, counts, inp.min_visibility,
                                                               sizes[0], cells)
        result = build_report(split, _header(opts, inp), inp.bands, rows, all_positive, inp.skipped, inp.thresholds,
                              masked)
        write_report(result, report, csv_path)
    if progress and summary:
        print_table(result, console)
        print_written(console, report, csv_path, opts.save_predictions)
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
