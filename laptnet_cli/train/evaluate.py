"""``laptnet eval``: dataset-level IoU per class, by scene condition and range band, for one or more
checkpoints in one run (spec §5, §7).

Each checkpoint's model runs once per sample; every (condition, band) row is accumulated from that
one pass: per batch the per-sample intersection and union counts (B, n) are added to the rows the
sample's scene belongs to with one matrix product, so a sample in "Night, after rain" counts in
the night, rain and all rows alike.
"""

from __future__ import annotations

import csv
import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from laptnet_cli.errors import LaptnetError

FORMAT = "laptnet-eval"


@dataclass
class Row:
    """The counts of one (checkpoint, condition) row: (n_classes,) and per band (n_bands, n_classes)."""

    checkpoint: str
    model: str
    condition: str
    classes: tuple
    intersection: np.ndarray
    union: np.ndarray
    band_intersection: np.ndarray
    band_union: np.ndarray
    samples: int = 0
    scenes: frozenset = frozenset()

    def classes_dict(self, inter=None, union=None) -> dict:
        inter = self.intersection if inter is None else inter
        union = self.union if union is None else union
        return {
            name: {"intersection": int(i), "union": int(u), "iou": (int(i) / int(u) if u else None)}
            for name, i, u in zip(self.classes, inter.tolist(), union.tolist(), strict=True)
        }


def parse_bands(text: str | None) -> list:
    """``"0,20,35,50"`` -> [(0, 20), (20, 35), (35, 50)] metres from the ego (Euclidean, cell centres)."""
    if not text:
        return []
    try:
        edges = [float(v) for v in text.replace(" ", "").split(",") if v]
    except ValueError:
        raise LaptnetError(
            f"--distance-bands: expected comma-separated metres such as 0,20,35,50, got '{text}'"
        ) from None
    if (
        len(edges) < 2
        or any(not math.isfinite(e) or e < 0 for e in edges)
        or any(b <= a for a, b in zip(edges, edges[1:], strict=False))
    ):
        raise LaptnetError(f"--distance-bands: need two or more increasing distances >= 0, got '{text}'")
    return list(zip(edges, edges[1:], strict=False))


def band_masks(grid, bands) -> np.ndarray:
    """bool (n_bands, H, W): cells whose centre's distance from the ego lies in [lo, hi)."""
    (xmin, _, dx), (ymin, _, dy) = grid.xbound, grid.ybound
    x = xmin + (np.arange(grid.H) + 0.5) * dx
    y = ymin + (np.arange(grid.W) + 0.5) * dy
    dist = np.hypot(x[:, None], y[None, :])
    return np.stack([(dist >= lo) & (dist < hi) for lo, hi in bands]) if bands else np.zeros((0, grid.H, grid.W), bool)


def band_name(band) -> str:
    return f"{band[0]:g}-{band[1]:g}m"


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

    from laptnet_cli.conditions import matches_condition
    from laptnet_cli.depth.format import DepthMaps
    from laptnet_cli.gt.format import GroundTruth
    from laptnet_cli.outputs import check_output_file
    from laptnet_cli.runtime import check_on_error, load_dataset, print_skipped, progress_bar
    from laptnet_cli.train.batches import EvalSamples, SampleReader, batch_problems, collate_eval
    from laptnet_cli.train.checkpoint import check_inputs_match, load_checkpoint, model_from_checkpoint
    from laptnet_cli.train.loop import (
        Dist,
        _loader_options,
        autocast,
        check_same_dataset,
        default_loader_workers,
        forward,
        resolve_device,
        resolve_precision,
        samples_with_depth,
        to_device,
    )

    console = console or Console(stderr=True)
    check_on_error(on_error)
    if not checkpoints:
        raise LaptnetError("--checkpoint: at least one checkpoint is needed")
    inputs = (("--dataroot", dataroot), ("--gt", gt_dir), ("--depth", depth_dir),
              *(("the run folder of --checkpoint", Path(p).expanduser().absolute().parent) for p in checkpoints))
    if save_predictions is not None:
        _check_prediction_folder(save_predictions, len(checkpoints), inputs, overwrite)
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
            target = _prediction_folder(save_predictions, len(ckpts), k, ckpt)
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
        preds_writer = _PredictionWriter(
            save_predictions, len(ckpts), k, ckpt, path, gt, conditions, samples, dataset, split
        )
        loader = torch.utils.data.DataLoader(
            EvalSamples(reader, [s.token for s in samples], on_error),
            batch_size=batch_size,
            shuffle=False,
            collate_fn=collate_eval,
            **_loader_options(workers if workers is not None else default_loader_workers(dev), dev),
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
        "tool_version": _version(),
        "split": split,
        "dataset": {"dataroot": str(Path(dataroot).resolve()), "version": version},
        "gt": str(gt.out.resolve()),
        "depth": str(depth.out.resolve()),
        "raster_rule": gt.manifest.get("raster_rule", "exact"),
        "grid": first["grid"],
        "preprocessing": first["preprocessing"],
        "distance_bands": [band_name(b) for b in bands],
        "rows": [
            _row_json(row, bands, ckpt) for row, ckpt in zip(all_rows, _repeat(ckpts, len(conditions)), strict=True)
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


#: The kind of a --save-predictions folder that holds one sub-folder per checkpoint (spec §8).
PRED_SET_KIND = "laptnet-pred-set"


def _check_prediction_folder(out, n_ckpts: int, inputs, overwrite: bool) -> None:
    """``--save-predictions``: a new or empty folder, or (with ``--overwrite``) predictions of an earlier
    eval of as many checkpoints; never an input, never a folder of another kind."""
    from laptnet_cli.gt.format import PRED_FORMAT
    from laptnet_cli.outputs import check_output_folder

    kind = PRED_FORMAT if n_ckpts == 1 else PRED_SET_KIND
    path = check_output_folder(out, kind, "--save-predictions", inputs, overwrite, command="eval")
    subs = [] if kind == PRED_FORMAT or not path.is_dir() else sorted(p for p in path.iterdir() if p.name != ".laptnet")
    for sub in subs:
        check_output_folder(sub, PRED_FORMAT, "--save-predictions", inputs, overwrite, command="eval")
    finished = [p for p in ([path] if kind == PRED_FORMAT else subs) if (p / "manifest.json").exists()]
    if finished and not overwrite:  # an interrupted eval's folder holds nothing finished: replaced as it is
        raise LaptnetError(f"--save-predictions {out}: holds the predictions of an earlier eval; pass --overwrite "
                           "to replace them or choose a new folder (nothing was written)")


def _prediction_folder(out, n_ckpts: int, k: int, ckpt: dict) -> Path:
    """Where checkpoint ``k``'s predictions go: DIR itself for one checkpoint, else DIR/<k>-<model>/."""
    return Path(out) if n_ckpts == 1 else Path(out) / f"{k}-{ckpt.get('model', 'model')}"


def _repeat(ckpts, times):
    for _, ckpt in ckpts:
        for _ in range(times):
            yield ckpt


def _row_json(row: Row, bands, ckpt) -> dict:
    out = {
        "checkpoint": row.checkpoint,
        "model": row.model,
        "condition": row.condition,
        "scenes": len(row.scenes),
        "samples": row.samples,
        "step": int(ckpt["step"]),
        "encoder": ckpt["model_config"].get("encoder"),
        "downsample": list(ckpt["downsample"]),
        "classes": row.classes_dict(),
    }
    if bands:
        out["bands"] = {
            band_name(b): row.classes_dict(row.band_intersection[k], row.band_union[k]) for k, b in enumerate(bands)
        }
    return out


def _version() -> str:
    from laptnet_cli import __version__

    return __version__


def write_csv(path, result: dict) -> None:
    """One line per (row, band, class): checkpoint, model, condition, band, scenes, samples, class, I, U, IoU."""
    import io

    from laptnet_cli.shards import atomic_write_bytes

    buffer = io.StringIO()
    writer = csv.writer(buffer)
    writer.writerow(
        ["checkpoint", "model", "condition", "band", "scenes", "samples", "class", "intersection", "union", "iou"]
    )
    for row in result["rows"]:
        groups = [("all", row["classes"])] + list(row.get("bands", {}).items())
        for band, classes in groups:
            for name, v in classes.items():
                iou = "" if v["iou"] is None else f"{v['iou']:.6f}"
                writer.writerow(
                    [
                        row["checkpoint"],
                        row["model"],
                        row["condition"],
                        band,
                        row["scenes"],
                        row["samples"],
                        name,
                        v["intersection"],
                        v["union"],
                        iou,
                    ]
                )
    atomic_write_bytes(Path(path), buffer.getvalue().encode())


def print_table(result: dict, console) -> None:
    """A row per (checkpoint, condition), a column per class (IoU %), with the all-positive reference."""
    from rich.table import Table

    classes = []
    for row in result["rows"]:
        classes += [c for c in row["classes"] if c not in classes]
    table = Table(title=f"IoU % on split '{result['split']}' ({result['raster_rule']} labels)")
    for name in ("model", "checkpoint", "condition", "scenes", "samples"):
        table.add_column(name, justify="right" if name in ("scenes", "samples") else "left")
    for name in classes:
        table.add_column(name, justify="right")

    def pct(v):
        return "-" if v is None else f"{100 * v:.1f}"

    for row in result["rows"]:
        table.add_row(
            row["model"],
            Path(row["checkpoint"]).name,
            row["condition"],
            str(row["scenes"]),
            str(row["samples"]),
            *[pct(row["classes"][c]["iou"]) if c in row["classes"] else "" for c in classes],
        )
    for condition, ious in (result.get("all_positive_iou") or {}).items():
        table.add_row("[dim]all-positive[/]", "", condition, "", "", *[pct(ious.get(c)) for c in classes])
    console.print(table)
    for row in result["rows"]:
        for band, values in row.get("bands", {}).items():
            console.print(
                f"  {row['model']} {row['condition']} {band}: "
                + "  ".join(f"{c} {pct(v['iou'])}" for c, v in values.items())
            )


class _PredictionWriter:
    """``--save-predictions DIR``: predicted grids in the GT format (spec §7), one row per sample,
    streamed: a shard of :data:`SHARD_SIZE` samples is written as soon as its predictions are in
    (the loader yields samples in order), so memory stays flat in the number of samples.

    One checkpoint writes DIR itself; several write DIR/<k>-<model>/ each.
    """

    SHARD_SIZE = 1000

    def __init__(self, out, n_ckpts, k, ckpt, path, gt, conditions, samples, dataset=None, split=None):
        self.enabled = out is not None
        if not self.enabled:
            return
        from laptnet_cli.gt.format import PRED_FORMAT, manifest_header
        from laptnet_cli.shards import ShardWriter, plan_shards

        target = _prediction_folder(out, n_ckpts, k, ckpt)
        self.classes = tuple(ckpt["classes"])
        self.samples = samples
        self.grid = gt.grid
        self.plan = plan_shards([s.token for s in samples], self.SHARD_SIZE)
        header = manifest_header(
            dataset,
            None if split in (None, "all") else [split],
            self.classes,
            gt.grid,
            gt.min_visibility,
            "parquet",
            format_name=PRED_FORMAT,
            extra={
                "checkpoint": str(Path(path).resolve()),
                "condition": ",".join(conditions),
                "step": int(ckpt["step"]),
                "raster_rule": gt.manifest.get("raster_rule", "exact"),
            },
        )
        self.writer = ShardWriter(target, header, ".parquet", self.plan, overwrite=True)
        self.buffer = {}  # sample index -> (n, H, W) bool, or None for a skipped sample
        self.next_shard = 0

    def skip(self, idx) -> None:
        """Samples that failed to load (``--on-error skip``): left out of their shard."""
        if self.enabled and len(idx):
            for i in idx:
                self.buffer[int(i)] = None
            self._flush()

    def add(self, idx, pred) -> None:
        if not self.enabled:
            return
        for i, grids in zip(idx.tolist(), pred, strict=True):
            self.buffer[i] = grids
        self._flush()

    def _flush(self) -> None:
        while self.next_shard < len(self.plan):
            first = self.next_shard * self.SHARD_SIZE
            rows = range(first, first + len(self.plan[self.next_shard]))
            if not all(i in self.buffer for i in rows):
                break
            self._write(self.next_shard, rows)
            self.next_shard += 1

    def _write(self, k: int, rows) -> None:
        from laptnet_cli.gt.format import build_shard, meta_columns, meta_row, write_shard

        grids_of = {i: self.buffer.pop(i) for i in rows}
        kept = [i for i in rows if grids_of[i] is not None]
        skipped = [{"sample_token": self.samples[i].token, "reason": "its images failed to load (see the report)"}
                   for i in rows if grids_of[i] is None]
        h, w = self.grid.H, self.grid.W
        stack = np.stack([grids_of[i] for i in kept]) if kept else np.zeros((0, len(self.classes), h, w), bool)
        meta = meta_columns(meta_row(self.samples[i]) for i in kept)
        grids = {name: stack[:, j] for j, name in enumerate(self.classes)}
        write_shard(self.writer, k, build_shard(meta, grids, self.classes, "parquet"), "parquet", skipped=skipped)

    def finish(self) -> None:
        if self.enabled:
            if self.next_shard != len(self.plan):
                raise LaptnetError(f"{self.writer.out_dir}: not every prediction arrived (internal error)")
            self.writer.finalize()
