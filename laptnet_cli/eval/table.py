"""The eval report's printed tables (spec §7's rows as a person reads them): a row per checkpoint and
condition, the threshold sweep and the range bands; the lines saying what was written and which conditions
matched nothing. The report's files are eval/format.py's."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from laptnet_cli.errors import LaptnetError
from laptnet_cli.eval.format import chosen_on_evaluated_split, mean_iou
from laptnet_cli.runtime import print_whole


def condition_label(row: dict) -> str:
    """A row's condition for the tables, with its protocol: ``all``, ``all, vis>=2``, ``all, -CAM_FRONT``."""
    parts = [row["condition"]]
    if row.get("min_visibility"):
        parts.append(f"vis>={row['min_visibility']}")
    if row.get("dropped_cameras"):
        parts.append("-" + "-".join(c.removeprefix("CAM_") for c in row["dropped_cameras"]))
    return ", ".join(parts)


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
                      condition_label(row), str(row["scenes"]), str(row["samples"]), *ious(row["classes"]))
    references = [(0, result.get("all_positive_iou") or {})]
    references += [(int(k), v) for k, v in (result.get("all_positive_iou_min_visibility") or {}).items()]
    for level, by_condition in references:
        for condition, reference in by_condition.items():
            values = [reference.get(c) for c in classes]
            label = condition_label({"condition": condition, "min_visibility": level})
            table.add_row("[dim]all-positive[/]", "", "", "", label, "", "", *map(_pct, values),
                          _pct(_mean(values)))
    print_whole(console, table)
    for note in chosen_on_evaluated_split(result):
        console.print(note, markup=False, highlight=False, soft_wrap=True)
    if result.get("thresholds"):
        print_sweep_table(result, classes, labels, console)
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
            bands.add_row(row["model"], labels[row["checkpoint"]], condition_label(row), band, str(row["samples"]),
                          *ious(values), end_section=k == len(items) - 1)
    print_whole(console, bands)


def print_sweep_table(result: dict, classes, labels: dict, console) -> None:
    """The threshold sweep's table: per (checkpoint, condition) and class, iou_max % and its threshold, captioned
    as chosen on the evaluated split itself."""
    from rich.table import Table

    thresholds = result["thresholds"]
    span = f"{thresholds[0]:g}..{thresholds[-1]:g}" if len(thresholds) > 1 else f"{thresholds[0]:g}"
    table = Table(title=f"iou_max % (at threshold) over {len(thresholds)} threshold(s) {span}, CHOSEN ON split "
                        f"'{result['split']}' ITSELF (BEVFusion's iou@max: in-sample, not a held-out number)")
    for name in ("model", "checkpoint", "condition"):
        table.add_column(name)
    for name in (*classes, "mean iou_max"):
        table.add_column(name, justify="right")
    for row in result["rows"]:
        cells = []
        for c in classes:
            v = row["classes"].get(c)
            cells.append("" if v is None else "-" if v["iou_max"] is None else
                         f"{_pct(v['iou_max'])} @{v['threshold_max']:g}")
        table.add_row(row["model"], labels[row["checkpoint"]], condition_label(row), *cells,
                      _pct(row.get("mean_iou_max")))
    print_whole(console, table)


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
