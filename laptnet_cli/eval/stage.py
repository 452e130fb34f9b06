"""``laptnet eval``: dataset-level IoU per class, by scene condition and range band, for one or more
checkpoints in one run (spec §5, §7).

Each checkpoint's model runs once per sample; every (condition, band) row is accumulated from that
one pass: per batch the per-sample intersection and union counts (B, n) are added to the rows the
sample's scene belongs to with one matrix product, so a sample in "Night, after rain" counts in
the night, rain and all rows alike.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from laptnet_cli import __version__
from laptnet_cli.errors import LaptnetError
from laptnet_cli.eval.predictions import PRED_SET_KIND, PredictionWriter, check_prediction_folder, prediction_folder
from laptnet_cli.eval.regions import band_masks, band_name, parse_bands
from laptnet_cli.eval.report import FORMAT, Row, print_table, repeat_per_condition, row_json, write_csv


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
) -> dict:
    """Evaluate checkpoints on ``split`` under each condition; write the report/CSV/predictions asked for.

    ``on_error="skip"``: a sample whose images cannot be read is left out of every row (and of the
    predictions) and listed in the report's ``skipped``; the default stops with its error.
    """
    from contextlib import ExitStack

    with ExitStack() as locks:
        return _evaluate(checkpoints, dataroot, version, gt_dir, depth_dir, split, conditions, batch_size, workers,
                         device, precision, report, csv_path, save_predictions, distance_bands, progress, console,
                         on_error, overwrite, locks)


def _evaluate(checkpoints, dataroot, version, gt_dir, depth_dir, split, conditions, batch_size, workers, device,
              precision, report, csv_path, save_predictions, distance_bands, progress, console, on_error,
              overwrite, locks) -> dict:
    import torch
    from rich.console import Console

    from laptnet_cli.batches.collate import batch_problems, collate_eval, to_device
    from laptnet_cli.batches.inputs import check_same_dataset, samples_with_depth
    from laptnet_cli.batches.reader import EvalSamples, SampleReader
    from laptnet_cli.conditions import matches_condition
    from laptnet_cli.depth.format import DepthMaps
    from laptnet_cli.device import (
        Dist,
        autocast,
        default_loader_workers,
        loader_options,
        resolve_device,
        resolve_precision,
    )
    from laptnet_cli.eval.predict import forward
    from laptnet_cli.gt.format import GroundTruth
    from laptnet_cli.outputs import check_output_file
    from laptnet_cli.runtime import check_on_error, load_dataset, print_skipped, progress_bar
    from laptnet_cli.train.checkpoint import check_inputs_match, load_checkpoint, model_from_checkpoint

    console = console or Console(stderr=True)
    check_on_error(on_error)
    if not checkpoints:
        raise LaptnetError("--checkpoint: at least one checkpoint is needed")
    inputs = (("--dataroot", dataroot), ("--gt", gt_dir), ("--depth", depth_dir),
              *(("the run folder of --checkpoint", Path(p).expanduser().absolute().parent) for p in checkpoints))
    if save_predictions is not None:
        check_prediction_folder(save_predictions, len(checkpoints), inputs, overwrite)
    written = (*inputs, ("--save-predictions", save_predictions))
    for option, target, kind in (("--report", report, "laptnet-eval"), ("--csv", csv_path, "laptnet-eval-csv")):
        if target is not None:
            check_output_file(target, kind, option, written)
            written = (*written, (option, target))
    if isinstance(batch_size, bool) or int(batch_size) < 1:
        raise LaptnetError(f"--batch-size: must be >= 1, got {batch_size}")
    conditions = [c.strip().lower() for c in (conditions or ["all"])]
    for c in conditions:
        matches_condition("", c)  # validates the word
    if len(set(conditions)) != len(conditions):
        raise LaptnetError(f"--condition: duplicate in {', '.join(conditions)}")
    bands = parse_bands(distance_bands)
    ckpts = [(Path(p), load_checkpoint(p)) for p in checkpoints]
    gt = GroundTruth.open(gt_dir)
    depth = DepthMaps.open(depth_dir)
    check_same_dataset(gt, depth)
    for path, ckpt in ckpts:
        check_inputs_match(ckpt, str(path), gt, depth)
    first = ckpts[0][1]
    for path, ckpt in ckpts[1:]:
        if ckpt["grid"] != first["grid"] or ckpt["preprocessing"] != first["preprocessing"]:
            raise LaptnetError(f"{path}: grid/preprocessing differ from {ckpts[0][0]}'s; evaluate them separately")

    dataset = load_dataset(dataroot, version, console, progress)
    samples = dataset.samples(None if split == "all" else [split])
    if not samples:
        raise LaptnetError(f"--split: split '{split}' of {version} holds no samples")
    gt_tokens = set(gt.tokens)
    absent = [s.token for s in samples if s.token not in gt_tokens]
    if absent:
        raise LaptnetError(f"{gt.out}: no ground truth for {len(absent)} of the {len(samples)} samples of split "
                           f"'{split}'")
    kept, skipped = samples_with_depth(depth, [s.token for s in samples], on_error, f"samples of split '{split}'")
    samples = [s for s in samples if s.token in set(kept)]
    member = np.array([[matches_condition(s.scene_description, c) for c in conditions] for s in samples])  # (S, R)
    evaluated = member.any(axis=1)
    samples = [s for s, keep in zip(samples, evaluated, strict=True) if keep]
    member = member[evaluated]

    if save_predictions is not None:  # one writing run per predictions folder (see OutputLock)
        from laptnet_cli.gt.format import PRED_FORMAT
        from laptnet_cli.shards import lock_output_folder

        if len(ckpts) > 1:
            from laptnet_cli.outputs import mark_folder
            from laptnet_cli.shards import OutputLock

            locks.enter_context(OutputLock(save_predictions))  # checked above; its sub-folders are checked below
            mark_folder(save_predictions, PRED_SET_KIND)
        for k, (_, ckpt) in enumerate(ckpts):
            target = prediction_folder(save_predictions, len(ckpts), k, ckpt)
            locks.enter_context(lock_output_folder(target, PRED_FORMAT, option="--save-predictions", inputs=inputs,
                                                   overwrite=overwrite))
    dev = resolve_device(device, Dist())
    dropped = np.zeros(len(samples), bool)  # samples whose images failed to load (--on-error skip)
    masks = torch.from_numpy(band_masks(gt.grid, bands)).to(dev)  # (n_bands, H, W)
    all_rows, all_positive = [], None
    for k, (path, ckpt) in enumerate(ckpts):
        classes = tuple(ckpt["classes"])
        prec = resolve_precision(precision, dev)
        model = model_from_checkpoint(ckpt, dev)
        factors = tuple(int(d) for d in ckpt["downsample"])
        reader = SampleReader(dataset, gt.out, depth.out, classes, factors, depth.preprocessing, gt.grid)
        n, r, nb = len(classes), len(conditions), len(bands)
        inter = np.zeros((r, n), np.int64)
        union = np.zeros((r, n), np.int64)
        b_inter = np.zeros((r, nb, n), np.int64)
        b_union = np.zeros((r, nb, n), np.int64)
        positives = np.zeros((r, n), np.int64)  # GT positives, for the all-positive reference
        preds_writer = PredictionWriter(
            save_predictions, len(ckpts), k, ckpt, path, gt, conditions, samples, dataset, split
        )
        loader = torch.utils.data.DataLoader(
            EvalSamples(reader, [s.token for s in samples], on_error),
            batch_size=batch_size,
            shuffle=False,
            collate_fn=collate_eval,
            **loader_options(workers if workers is not None else default_loader_workers(dev), dev),
        )
        with progress_bar(f"eval {path.name}", console, progress) as bar, torch.no_grad():
            task = bar.add_task("eval", total=len(samples), rate="")
            for batch in loader:
                problems = batch_problems(batch)
                for entry in problems:
                    if not dropped[entry["index"]]:
                        dropped[entry["index"]] = True
                        skipped.append({"sample_token": entry["sample_token"], "reason": entry["reason"]})
                preds_writer.skip([entry["index"] for entry in problems])
                bar.update(task, advance=len(problems))
                if "target" not in batch:
                    continue
                idx = batch["index"].numpy()
                batch = to_device(batch, dev, True)
                with autocast(dev, prec):
                    logits = forward(model, batch, factors)
                pred = logits.float() > 0  # (B, n, H, W)
                true = batch["target"] > 0.5
                i_map, u_map = pred & true, pred | true
                rows_of = torch.from_numpy(member[idx].astype(np.int64))  # (B, R)
                i_cnt = i_map.sum(dim=(2, 3)).cpu().long()  # (B, n)
                u_cnt = u_map.sum(dim=(2, 3)).cpu().long()
                inter += (rows_of.T @ i_cnt).numpy()
                union += (rows_of.T @ u_cnt).numpy()
                positives += (rows_of.T @ true.sum(dim=(2, 3)).cpu().long()).numpy()
                if nb:
                    bi = torch.einsum("bnhw,khw->bkn", i_map.float(), masks.float()).round().long().cpu()  # (B, nb, n)
                    bu = torch.einsum("bnhw,khw->bkn", u_map.float(), masks.float()).round().long().cpu()
                    b_inter += torch.einsum("br,bkn->rkn", rows_of, bi).numpy()
                    b_union += torch.einsum("br,bkn->rkn", rows_of, bu).numpy()
                preds_writer.add(idx, pred.cpu().numpy())
                bar.update(task, advance=len(idx))
        preds_writer.finish()
        cells = gt.grid.H * gt.grid.W
        for c, condition in enumerate(conditions):
            in_row = member[:, c] & ~dropped
            row = Row(
                str(path),
                ckpt.get("model", ckpt["model_config"].get("model")),
                condition,
                classes,
                inter[c],
                union[c],
                b_inter[c],
                b_union[c],
                int(in_row.sum()),
                frozenset(s.scene_name for s, m in zip(samples, in_row, strict=True) if m),
            )
            all_rows.append(row)
        if all_positive is None:
            all_positive = {
                condition: {
                    name: (int(positives[c, j]) / (int((member[:, c] & ~dropped).sum()) * cells)
                           if (member[:, c] & ~dropped).any() else None)
                    for j, name in enumerate(classes)
                }
                for c, condition in enumerate(conditions)
            }

    result = {
        "format": FORMAT,
        "format_version": 1,
        "tool_version": __version__,
        "split": split,
        "dataset": {"dataroot": str(Path(dataroot).resolve()), "version": version},
        "gt": str(gt.out.resolve()),
        "depth": str(depth.out.resolve()),
        "raster_rule": gt.manifest.get("raster_rule", "exact"),
        "grid": first["grid"],
        "preprocessing": first["preprocessing"],
        "distance_bands": [band_name(b) for b in bands],
        "rows": [
            row_json(row, bands, ckpt)
            for row, ckpt in zip(all_rows, repeat_per_condition(ckpts, len(conditions)), strict=True)
        ],
        "all_positive_iou": all_positive,
    }
    if skipped:  # only then: a report without errors keeps its keys
        result["skipped"] = skipped
    if report:
        from laptnet_cli.shards import atomic_write_bytes

        atomic_write_bytes(Path(report), (json.dumps(result, indent=2) + "\n").encode())
    if csv_path:
        write_csv(csv_path, result)
    if progress:
        print_table(result, console)
        print_skipped(skipped, console, "the report" if report else "the report (--report)")
    return result


