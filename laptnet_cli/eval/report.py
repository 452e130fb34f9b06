"""The eval report (spec §7): rows of intersections and unions, as JSON, CSV and a table."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

from laptnet_cli.errors import LaptnetError
from laptnet_cli.outputs import CSV_KIND, REPORT_KIND
from laptnet_cli.regions import band_name
from laptnet_cli.runtime import print_whole

FORMAT = REPORT_KIND  # spec §7's "format" of the JSON report


def classes_json(classes, counts, row: int, region: int, sweep=None) -> dict:
    """``{class: {"intersection", "union", "iou"}}`` of one (row, region) of an IoUCounts (spec §7); with
    ``sweep`` (:func:`laptnet_cli.eval.thresholds.sweep`), each cell also holds ``thresholds``, ``iou_max``
    and ``threshold_max``."""
    inter, union = counts.inter[row, region].tolist(), counts.union[row, region].tolist()
    out = {
        name: {"intersection": int(i), "union": int(u), "iou": (int(i) / int(u) if u else None)}
        for name, i, u in zip(classes, inter, union, strict=True)
    }
    if sweep is not None:
        from laptnet_cli.eval.thresholds import threshold_cells

        thresholds, t_inter, t_union = sweep
        for j, name in enumerate(classes):
            out[name].update(threshold_cells(thresholds, t_inter[row, region, j], t_union[row, region, j]))
    return out


def mean_iou(classes: dict, key: str = "iou"):
    """The mean of a row's class IoUs (``key``: or their iou_max) over the classes where it is defined (a
    non-empty union); None if none is."""
    ious = [v[key] for v in classes.values() if v[key] is not None]
    return sum(ious) / len(ious) if ious else None


def row_sizes(scene_names, in_rows: np.ndarray) -> tuple[list, list]:
    """(samples, scenes) per row from each sample's scene name and the bool (samples, rows) it counts in."""
    samples = [int(n) for n in in_rows.sum(axis=0)]
    scenes = [len({s for s, m in zip(scene_names, in_rows[:, r], strict=True) if m}) for r in range(in_rows.shape[1])]
    return samples, scenes


def report_rows(head: dict, tail: dict, classes, conditions, counts, sizes, bands, sweep=None) -> list:
    """The report's rows of one checkpoint (or prediction folder), one per condition: ``head`` ("checkpoint",
    "model"), then "condition", "scenes", "samples", ``tail`` (eval: "step", "encoder", "downsample"), then
    "classes", "mean_iou" (:func:`mean_iou`) and "bands" from ``counts`` (rows: the conditions; regions: the
    whole grid, then the bands). ``sizes``: the (samples, scenes) of :func:`row_sizes`. ``sweep``: the
    threshold sweep's counts (:func:`laptnet_cli.eval.thresholds.sweep`) for every class cell, bands
    included, and the row's ``mean_iou_max``."""
    samples, scenes = sizes
    rows = []
    for r, condition in enumerate(conditions):
        row = {**head, "condition": condition, "scenes": scenes[r], "samples": samples[r], **tail,
               "classes": classes_json(classes, counts, r, 0, sweep)}
        row["mean_iou"] = mean_iou(row["classes"])
        if sweep is not None:
            row["mean_iou_max"] = mean_iou(row["classes"], "iou_max")
        if bands:
            row["bands"] = {band_name(b): classes_json(classes, counts, r, k + 1, sweep) for k, b in enumerate(bands)}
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


def build_report(split: str, header: dict, bands, rows: list, all_positive: dict, skipped=None,
                 thresholds=None) -> dict:
    """The JSON report (spec §7): format keys, ``split``, ``header`` (where the inputs came from), the
    bands, rows and all-positive reference; ``skipped`` only when a sample was; with ``thresholds`` (the
    sweep) their list and the note that the max was chosen on this split."""
    from laptnet_cli import __version__
    from laptnet_cli.eval.thresholds import SELECTION_NOTE

    result = {"format": FORMAT, "format_version": 1, "tool_version": __version__, "split": split, **header,
              "distance_bands": [band_name(b) for b in bands], "rows": rows, "all_positive_iou": all_positive}
    if thresholds:
        result["thresholds"] = [float(t) for t in thresholds]
        result["threshold_selection"] = SELECTION_NOTE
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


def csv_lines(v: dict, sweep: bool) -> list:
    """``(decision, threshold, intersection, union, iou)`` of one class cell's CSV lines: the cell itself
    (decision logit>0); with the sweep, each threshold's, then the max's (decision max-on-evaluated-split, the
    counts of threshold_max; none when every union is 0)."""
    from laptnet_cli.outputs import CSV_DECISIONS

    lines = [(CSV_DECISIONS[0], "", v["intersection"], v["union"], v["iou"])]
    if sweep:
        best = [e for e in v["thresholds"] if v["threshold_max"] is not None and e["threshold"] == v["threshold_max"]]
        for decision, entries in ((CSV_DECISIONS[1], v["thresholds"]), (CSV_DECISIONS[2], best[:1])):
            lines += [(decision, repr(float(e["threshold"])), e["intersection"], e["union"], e["iou"]) for e in entries]
    return lines


def write_csv(path, result: dict) -> None:
    """One line per (row, band, class): checkpoint, model, condition, band, scenes, samples, class, I, U, IoU;
    with a threshold sweep, the columns decision and threshold too, and a line per threshold and one of the max
    (:func:`csv_lines`)."""
    import io

    from laptnet_cli.outputs import CSV_HEADER, CSV_SWEEP_COLUMNS
    from laptnet_cli.shards import atomic_write_bytes

    sweep = bool(result.get("thresholds"))
    buffer = io.StringIO()
    writer = csv.writer(buffer)
    writer.writerow((CSV_HEADER + ("," + CSV_SWEEP_COLUMNS if sweep else "")).split(","))
    for row in result["rows"]:
        groups = [("all", row["classes"])] + list(row.get("bands", {}).items())
        for band, classes in groups:
            for name, v in classes.items():
                for decision, threshold, inter, union, iou in csv_lines(v, sweep):
                    line = [row["checkpoint"], row["model"], row["condition"], band, row["scenes"], row["samples"],
                            name, inter, union, "" if iou is None else f"{iou:.6f}"]
                    writer.writerow(line + ([decision, threshold] if sweep else []))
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
            bands.add_row(row["model"], labels[row["checkpoint"]], row["condition"], band, str(row["samples"]),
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
        table.add_row(row["model"], labels[row["checkpoint"]], row["condition"], *cells,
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


# --- checks of the threshold sweep (laptnet verify) --------------------------------------------------------
SWEEP_TOLERANCE = 1e-9


def _count(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool) and v >= 0


def _number(v) -> bool:
    import math

    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def sweep_problems(report: dict, where) -> list:
    """Every problem of an eval report's threshold sweep (spec §7, ``--thresholds``), one line each: the
    top-level ``thresholds`` and ``threshold_selection``; in every class cell (bands included) each threshold's
    counts and iou = I / U, intersections not growing with the threshold, ``iou_max`` the max of the IoUs and
    ``threshold_max`` the smallest threshold reaching it; the bands' counts at each threshold within the whole
    grid's; each row's ``mean_iou_max``. A report without a sweep has none of these keys."""
    thresholds = report.get("thresholds")
    rows = [r for r in report.get("rows") or [] if isinstance(r, dict)]
    cells = any(isinstance(v, dict) and "thresholds" in v for r in rows for v in (r.get("classes") or {}).values())
    if thresholds is None:
        return [f"{where}: class cells hold 'thresholds' but the report has no top-level 'thresholds'"] if cells else []
    if (not isinstance(thresholds, list) or not thresholds or not all(_number(t) and 0 <= t <= 1 for t in thresholds)
            or any(b <= a for a, b in zip(thresholds, thresholds[1:], strict=False))):
        return [f"{where}: 'thresholds' must be an increasing list of numbers in [0, 1] (got {thresholds!r})"]
    problems = []
    note = report.get("threshold_selection")
    if not isinstance(note, str) or "evaluated split itself" not in note:
        problems.append(f"{where}: 'threshold_selection' must say that iou_max was chosen on the evaluated split "
                        f"itself (got {note!r})")
    for k, row in enumerate(report.get("rows") or []):
        if not isinstance(row, dict) or not isinstance(row.get("classes"), dict):
            continue  # the row's own checks say so
        at = f"{where}: rows[{k}] ({row.get('checkpoint')}, {row.get('condition')})"
        problems += _row_sweep_problems(at, row, thresholds)
    return problems


def _row_sweep_problems(at: str, row: dict, thresholds: list) -> list:
    problems, whole, bands = [], {}, {}
    for name, cell in row["classes"].items():
        found, whole[name] = _cell_sweep_problems(f"{at}, class '{name}'", cell, thresholds)
        problems += found
    for band, classes in (row.get("bands") or {}).items():
        for name, cell in (classes.items() if isinstance(classes, dict) else ()):
            found, counts = _cell_sweep_problems(f"{at}, band '{band}', class '{name}'", cell, thresholds)
            problems += found
            if counts is not None:
                bands.setdefault(name, []).append(counts)
    for name, parts in bands.items():  # bands are disjoint parts of the grid
        if whole.get(name) is None:
            continue
        for n, (t, (i, u)) in enumerate(zip(thresholds, whole[name], strict=True)):
            bi, bu = sum(p[n][0] for p in parts), sum(p[n][1] for p in parts)
            if bi > i or bu > u:
                problems.append(f"{at}, class '{name}', threshold {t:g}: its bands sum to more than the whole grid "
                                f"(intersection {bi} > {i} or union {bu} > {u})")
                break
    if "mean_iou_max" not in row:
        problems.append(f"{at}: no 'mean_iou_max' although the report sweeps thresholds")
    else:
        values = [v.get("iou_max") for v in row["classes"].values() if isinstance(v, dict)]
        values = [v for v in values if _number(v)]
        expected, got = (sum(values) / len(values) if values else None), row["mean_iou_max"]
        if (expected is None) != (got is None) or expected is not None and (
                not _number(got) or abs(got - expected) > SWEEP_TOLERANCE):
            problems.append(f"{at}: mean_iou_max {got!r} is not the mean of its classes' iou_max ({expected!r})")
    return problems


def _cell_sweep_problems(at: str, cell, thresholds: list) -> tuple:
    """(problems, [(I, U) per threshold] or None) of one class cell's sweep keys."""
    if not isinstance(cell, dict):
        return [], None  # the cell's own checks say so
    entries = cell.get("thresholds")
    if not isinstance(entries, list) or len(entries) != len(thresholds) or not all(isinstance(e, dict)
                                                                                   for e in entries):
        return [f"{at}: 'thresholds' must list one {{threshold, intersection, union, iou}} per threshold of the "
                f"report ({len(thresholds)})"], None
    problems, counts = [], []
    for t, e in zip(thresholds, entries, strict=True):
        i, u, iou = e.get("intersection"), e.get("union"), e.get("iou", "missing")
        where = f"{at}, threshold {e.get('threshold')!r}"
        if e.get("threshold") != t:
            problems.append(f"{where}: expected threshold {t!r} (the report's thresholds, in order)")
        if not _count(i) or not _count(u):
            problems.append(f"{where}: intersection and union must be integers >= 0 (got {i!r}, {u!r})")
            return problems, None
        if i > u:
            problems.append(f"{where}: intersection {i} exceeds union {u}")
        if u == 0 and iou is not None:
            problems.append(f"{where}: iou {iou!r} where union is 0 (must be null)")
        elif u and (not _number(iou) or abs(iou - i / u) > SWEEP_TOLERANCE):
            problems.append(f"{where}: iou {iou!r} is not intersection / union = {i}/{u} = {i / u:.6f}")
        counts.append((i, u))
    for n in range(1, len(counts)):
        if counts[n][0] > counts[n - 1][0]:
            problems.append(f"{at}: intersection grows from {counts[n - 1][0]} at threshold {thresholds[n - 1]:g} to "
                            f"{counts[n][0]} at {thresholds[n]:g} (a higher threshold keeps a subset of the positive "
                            "cells)")
    ious = [(i / u, t) for t, (i, u) in zip(thresholds, counts, strict=True) if u]
    best = max(ious, key=lambda p: p[0])[0] if ious else None
    first = next(t for v, t in ious if v == best) if ious else None
    got, got_t = cell.get("iou_max", "missing"), cell.get("threshold_max", "missing")
    if best is None:
        if got is not None or got_t is not None:
            problems.append(f"{at}: iou_max {got!r} / threshold_max {got_t!r} where every union is 0 (must be null)")
    else:
        if not _number(got) or abs(got - best) > SWEEP_TOLERANCE:
            problems.append(f"{at}: iou_max {got!r} is not the max of its threshold IoUs ({best:.6f})")
        if got_t != first:
            problems.append(f"{at}: threshold_max {got_t!r} is not the (first) threshold of the max IoU ({first!r})")
    return problems, counts
