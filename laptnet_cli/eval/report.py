"""The eval report (spec §7): rows of intersections and unions, as JSON, CSV and a table."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

from laptnet_cli.errors import LaptnetError
from laptnet_cli.eval.regions import band_name
from laptnet_cli.outputs import CSV_KIND, REPORT_KIND
from laptnet_cli.runtime import print_whole

FORMAT = REPORT_KIND  # spec §7's "format" of the JSON report


def classes_json(classes, counts, row: int, region: int) -> dict:
    """``{class: {"intersection", "union", "iou"}}`` of one (row, region) of an IoUCounts (spec §7)."""
    inter, union = counts.inter[row, region].tolist(), counts.union[row, region].tolist()
    return {
        name: {"intersection": int(i), "union": int(u), "iou": (int(i) / int(u) if u else None)}
        for name, i, u in zip(classes, inter, union, strict=True)
    }


def mean_iou(classes: dict):
    """The mean of a row's class IoUs over the classes with a defined IoU (a non-empty union); None if none is."""
    ious = [v["iou"] for v in classes.values() if v["iou"] is not None]
    return sum(ious) / len(ious) if ious else None


def row_sizes(scene_names, in_rows: np.ndarray) -> tuple[list, list]:
    """(samples, scenes) per row from each sample's scene name and the bool (samples, rows) it counts in."""
    samples = [int(n) for n in in_rows.sum(axis=0)]
    scenes = [len({s for s, m in zip(scene_names, in_rows[:, r], strict=True) if m}) for r in range(in_rows.shape[1])]
    return samples, scenes


def report_rows(head: dict, tail: dict, classes, conditions, counts, sizes, bands) -> list:
    """The report's rows of one checkpoint (or prediction folder), one per condition: ``head`` ("checkpoint",
    "model"), then "condition", "scenes", "samples", ``tail`` (eval: "step", "encoder", "downsample"), then
    "classes", "mean_iou" (:func:`mean_iou`) and "bands" from ``counts`` (rows: the conditions; regions: the
    whole grid, then the bands). ``sizes``: the (samples, scenes) of :func:`row_sizes`."""
    samples, scenes = sizes
    rows = []
    for r, condition in enumerate(conditions):
        row = {**head, "condition": condition, "scenes": scenes[r], "samples": samples[r], **tail,
               "classes": classes_json(classes, counts, r, 0)}
        row["mean_iou"] = mean_iou(row["classes"])
        if bands:
            row["bands"] = {band_name(b): classes_json(classes, counts, r, k + 1) for k, b in enumerate(bands)}
        rows.append(row)
    return rows


def checkpoint_choice(path, ckpt: dict) -> dict:
    """How the checkpoint file of a row was chosen, from the file's name in its run folder and what the checkpoint
    records (its step, the best validation so far, the validation split and interval): ``{"file", "rule",
    "split", "metric", "value", "best_step", "text"}``. ``rule``: ``best_val`` (best.pt: the best mean IoU on
    the validation split among the run's checkpoints so far), ``last`` (last.pt: the latest step),
    ``kept_step`` (step-N.pt, --save-every), ``given`` (any other file)."""
    from laptnet_cli.run_folder import RunFolder

    name = Path(path).name
    train_cfg = ckpt.get("train_config") or {}
    split = train_cfg.get("val_split") or None
    best = ckpt.get("best") or {}
    best_step, value = best.get("step"), best.get("mean_iou")
    step = int(ckpt["step"])
    every = train_cfg.get("val_every")
    where = f"split '{split}'" + (f", validated every {every} steps" if every else "")
    if name == RunFolder.BEST and split:
        rule, text = "best_val", f"best.pt: the best mean IoU on {where}, at step {step}"
    elif name == RunFolder.LAST:
        rule, text = "last", f"last.pt: the run's latest step, {step}; not chosen on validation"
    elif RunFolder.STEP_NAME.fullmatch(name):
        rule, text = "kept_step", f"{name}: the checkpoint kept at step {step} (--save-every); not chosen on validation"
    else:
        rule, text = "given", f"{name}: a checkpoint file of step {step}"
    if rule != "best_val" and split and best_step is not None:
        text += f" (the best on {where} up to it: step {best_step})"
    return {"file": name, "rule": rule, "split": split if rule == "best_val" else None,
            "metric": "mean_iou" if rule == "best_val" else None, "value": value if rule == "best_val" else None,
            "best_step": best_step, "text": text}


def chosen_on_evaluated_split(result: dict) -> list:
    """One note per checkpoint chosen on the very split this report evaluates (best.pt on val, evaluated on
    val): its IoU is the best of several validations of that split, so it flatters the model."""
    notes, seen = [], set()
    for row in result["rows"]:
        chosen = row.get("chosen") or {}
        if row["checkpoint"] in seen or chosen.get("rule") != "best_val" or chosen.get("split") != result["split"]:
            continue
        seen.add(row["checkpoint"])
        notes.append(f"note: {row['checkpoint']} ({row['model']}, step {row.get('step')}) was chosen on split "
                     f"'{chosen['split']}', the split evaluated here: its IoU is the best of the run's validations of "
                     "it, not a held-out figure (last.pt is chosen on nothing)")
    return notes


def all_positive_iou(classes, conditions, counts, samples, cells: int) -> dict:
    """The IoU an all-positive grid would score per condition: the positive fraction of the GT cells."""
    return {
        condition: {name: (int(counts.positives[r, 0, j]) / (samples[r] * cells) if samples[r] else None)
                    for j, name in enumerate(classes)}
        for r, condition in enumerate(conditions)
    }


def build_report(split: str, header: dict, bands, rows: list, all_positive: dict, skipped=None) -> dict:
    """The JSON report (spec §7): format keys, ``split``, ``header`` (where the inputs came from), the
    bands, rows and all-positive reference; ``skipped`` only when a sample was."""
    from laptnet_cli import __version__

    result = {"format": FORMAT, "format_version": 1, "tool_version": __version__, "split": split, **header,
              "distance_bands": [band_name(b) for b in bands], "rows": rows, "all_positive_iou": all_positive}
    if skipped:  # only then: a report without errors keeps its keys
        result["skipped"] = skipped
    return result


def check_report_files(report, csv_path, inputs) -> None:
    """``--report`` and ``--csv`` through the write rule (spec §8), before anything is computed: they replace
    only a report/CSV laptnet wrote and are none of the ``inputs`` ((option, path) pairs), nor each other;
    they may lie inside a checkpoint's run folder (RUN/eval.json), never on a name of its layout."""
    from laptnet_cli.outputs import check_output_file

    written = tuple(inputs)
    for option, target, kind in (("--report", report, FORMAT), ("--csv", csv_path, CSV_KIND)):
        if target is not None:
            check_output_file(target, kind, option, written, inside_runs=True)
            written = (*written, (option, target))


def write_report(result: dict, report=None, csv_path=None) -> None:
    """Write the JSON report and the CSV asked for (each atomically)."""
    if report:
        import json

        from laptnet_cli.shards import atomic_write_bytes

        atomic_write_bytes(Path(report), (json.dumps(result, indent=2) + "\n").encode())
    if csv_path:
        write_csv(csv_path, result)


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


def checkpoint_labels(paths) -> dict:
    """A short label per checkpoint path: its run folder and file (``laptnet/best.pt``), or, where that
    names two of ``paths`` alike, the shortest longer suffix that tells them all apart."""
    import os

    parts = {p: Path(os.path.abspath(os.path.expanduser(p))).parts for p in dict.fromkeys(paths)}
    longest = max((len(v) for v in parts.values()), default=1)
    for n in range(2, longest + 1):
        labels = {p: "/".join(v[-n:]) for p, v in parts.items()}
        if len(set(labels.values())) == len(labels):
            return labels
    return {p: str(p) for p in parts}


#: The table's short words for a row's checkpoint_choice rule.
CHOSEN_WORDS = {"best_val": "best on {split}", "last": "last step", "kept_step": "kept step", "given": "given"}


def _chosen(row: dict) -> str:
    chosen = row.get("chosen") or {}
    return CHOSEN_WORDS.get(chosen.get("rule"), "").format(split=chosen.get("split"))


def _pct(v):
    return "-" if v is None else f"{100 * v:.1f}"


def _mean(values):
    values = [v for v in values if v is not None]
    return sum(values) / len(values) if values else None


def print_table(result: dict, console) -> None:
    """A row per (checkpoint, condition), a column per class (IoU %) and the mean IoU, with the all-positive
    reference; then, with range bands, one table of a row per (checkpoint, condition, band)."""
    from rich.table import Table

    rows = result["rows"]
    classes = []
    for row in rows:
        classes += [c for c in row["classes"] if c not in classes]
    labels = checkpoint_labels(row["checkpoint"] for row in rows)
    table = Table(title=f"IoU % on split '{result['split']}' ({result['raster_rule']} labels)")
    for name in ("model", "checkpoint", "step", "chosen", "condition", "scenes", "samples"):
        table.add_column(name, justify="right" if name in ("step", "scenes", "samples") else "left")
    for name in (*classes, "mean IoU"):
        table.add_column(name, justify="right")

    def ious(values: dict) -> list:
        cells = [_pct(values[c]["iou"]) if c in values else "" for c in classes]
        return [*cells, _pct(mean_iou(values))]

    for row in rows:
        table.add_row(row["model"], labels[row["checkpoint"]], str(row.get("step", "")), _chosen(row),
                      row["condition"], str(row["scenes"]), str(row["samples"]), *ious(row["classes"]))
    for condition, reference in (result.get("all_positive_iou") or {}).items():
        values = [reference.get(c) for c in classes]
        table.add_row("[dim]all-positive[/]", "", "", "", condition, "", "", *map(_pct, values),
                      _pct(_mean(values)))
    print_whole(console, table)
    for note in chosen_on_evaluated_split(result):
        console.print(note, markup=False, highlight=False, soft_wrap=True)
    if not any(row.get("bands") for row in rows):
        return
    bands = Table(title=f"IoU % by range band (distance from the ego) on split '{result['split']}'")
    for name in ("model", "checkpoint", "condition", "band", "samples"):
        bands.add_column(name, justify="right" if name == "samples" else "left")
    for name in (*classes, "mean IoU"):
        bands.add_column(name, justify="right")
    for row in rows:
        items = list(row.get("bands", {}).items())
        for k, (band, values) in enumerate(items):
            bands.add_row(row["model"], labels[row["checkpoint"]], row["condition"], band, str(row["samples"]),
                          *ious(values), end_section=k == len(items) - 1)
    print_whole(console, bands)


def print_written(console, report=None, csv_path=None, predictions=None) -> None:
    """One line per output written: where the report, the CSV and the predictions are."""
    for what, path in (("report", report), ("CSV", csv_path), ("predictions", predictions)):
        if path is not None:
            console.print(f"wrote the {what}: {Path(path).resolve()}", markup=False, highlight=False, soft_wrap=True)


def warn_unmatched_conditions(conditions, member, where: str, console) -> None:
    """A one-line warning per condition that no sample of ``member`` (bool (samples, conditions)) matches:
    its rows stay, with 0 samples and empty IoUs. ``where``: the samples, e.g. "split 'val'". Such a condition
    that is a close misspelling of a built-in one (``nigth``) is an error instead, with the suggestion."""
    from laptnet_cli.conditions import misspelt_builtin

    unmatched = [c for c, hit in zip(conditions, np.asarray(member, bool).any(axis=0), strict=True) if not hit]
    for condition in unmatched:
        hint = misspelt_builtin(condition)
        if hint:
            raise LaptnetError(f"--condition {condition}: matches no scene of {where}{hint} (a word of the scene "
                               "descriptions is matched as it is; built in: all, night, rain, day, dry)")
    for condition, hit in zip(conditions, np.asarray(member, bool).any(axis=0), strict=True):
        if not hit:
            console.print(f"warning: --condition {condition} matches no scene of {where}; its rows have 0 "
                          "samples and empty IoUs", markup=False, highlight=False, soft_wrap=True)
