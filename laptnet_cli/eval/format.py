"""The eval report's format (spec §7): rows of intersections and unions, as JSON and CSV; the one reader of
the JSON report and the checks of both files (laptnet verify). The printed tables are eval/table.py's."""

from __future__ import annotations

import csv
import io
import math
from pathlib import Path

import numpy as np

from laptnet_cli.errors import LaptnetError
from laptnet_cli.outputs import CSV_HEADER, CSV_KIND, REPORT_KIND
from laptnet_cli.regions import band_name

FORMAT, FORMAT_VERSION = REPORT_KIND, 1  # spec §7's "format" of the JSON report, and the version this tool writes
#: How far a stored IoU may be from intersection / union (:func:`verify_report`, :func:`verify_csv`): JSON
#: keeps a float exactly (a rounding slack only), the CSV six decimals.
JSON_TOLERANCE, CSV_TOLERANCE = 1e-9, 5.1e-7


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


def report_rows(head: dict, tail: dict, classes, conditions, counts, sizes, bands, sweep=None, keys=None) -> list:
    """The report's rows of one checkpoint (or prediction folder), one per condition: ``head`` ("checkpoint",
    "model"), then "condition", ``keys`` (the protocol's row keys of spec §5: "min_visibility",
    "dropped_cameras"), "scenes", "samples", ``tail`` (eval: "step", "encoder", "downsample"), then
    "classes", "mean_iou" (:func:`mean_iou`) and "bands" from ``counts`` (rows: the conditions; regions: the
    whole grid, then the bands). ``sizes``: the (samples, scenes) of :func:`row_sizes`. ``sweep``: the
    threshold sweep's counts (:func:`laptnet_cli.eval.thresholds.sweep`) for every class cell, bands
    included, and the row's ``mean_iou_max``."""
    samples, scenes = sizes
    rows = []
    for r, condition in enumerate(conditions):
        row = {**head, "condition": condition, **(keys or {}), "scenes": scenes[r], "samples": samples[r], **tail,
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


def all_positive_iou(classes, conditions, counts, samples, cells: int, unmasked: bool = False) -> dict:
    """The IoU an all-positive grid would score per condition: the positive fraction of the GT cells, of the cells
    an ignore mask (``--min-visibility``) leaves in (its positives over the cells not ignored); ``unmasked``:
    without the mask (the ignored cells are GT positives, added back)."""
    def iou(r, j):
        kept = samples[r] * cells - (0 if unmasked else int(counts.ignored[r, 0, j]))
        positives = int(counts.positives[r, 0, j]) + (int(counts.ignored[r, 0, j]) if unmasked else 0)
        return positives / kept if samples[r] and kept else None

    return {condition: {name: iou(r, j) for j, name in enumerate(classes)} for r, condition in enumerate(conditions)}


def all_positive_levels(classes, conditions, counts: list, levels, samples, cells: int) -> tuple:
    """``(all_positive_iou, by_level)``: the unmasked all-positive IoUs (spec §7's key, whatever the levels), and
    per ``--min-visibility`` K > 0 (``{"K": {condition: {class: iou}}}``, None when none is) those of K's mask;
    ``counts``: an IoUCounts per level."""
    plain = all_positive_iou(classes, conditions, counts[0], samples, cells, unmasked=True)
    masked = {str(k): all_positive_iou(classes, conditions, c, samples, cells) for k, c in zip(levels, counts,
                                                                                             strict=True) if k}
    return plain, masked or None


def build_report(split: str, header: dict, bands, rows: list, all_positive: dict, skipped=None,
                 thresholds=None, all_positive_masked=None) -> dict:
    """The JSON report (spec §7): format keys, ``split``, ``header`` (where the inputs came from), the
    bands, rows and all-positive reference; ``skipped`` only when a sample was; with ``thresholds`` (the
    sweep) their list and the note that the max was chosen on this split; ``all_positive_masked``
    (:func:`all_positive_levels`) as ``all_positive_iou_min_visibility`` when a row set has K > 0."""
    from laptnet_cli import __version__
    from laptnet_cli.eval.thresholds import SELECTION_NOTE

    result = {"format": FORMAT, "format_version": FORMAT_VERSION, "tool_version": __version__, "split": split, **header,
              "distance_bands": [band_name(b) for b in bands], "rows": rows, "all_positive_iou": all_positive}
    if all_positive_masked:
        result["all_positive_iou_min_visibility"] = all_positive_masked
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

    from laptnet_cli.outputs import CSV_HEADER, CSV_PROTOCOL_COLUMNS, CSV_SWEEP_COLUMNS
    from laptnet_cli.shards import atomic_write_bytes

    sweep = bool(result.get("thresholds"))
    protocol = has_protocol_rows(result)
    buffer = io.StringIO()
    writer = csv.writer(buffer)
    writer.writerow((CSV_HEADER + ("," + CSV_SWEEP_COLUMNS if sweep else "")
                     + ("," + CSV_PROTOCOL_COLUMNS if protocol else "")).split(","))
    for row in result["rows"]:
        groups = [("all", row["classes"])] + list(row.get("bands", {}).items())
        keys = [row.get("min_visibility", 0), ",".join(row.get("dropped_cameras") or [])] if protocol else []
        for band, classes in groups:
            for name, v in classes.items():
                for decision, threshold, inter, union, iou in csv_lines(v, sweep):
                    line = [row["checkpoint"], row["model"], row["condition"], band, row["scenes"], row["samples"],
                            name, inter, union, "" if iou is None else f"{iou:.6f}"]
                    writer.writerow(line + ([decision, threshold] if sweep else []) + keys)
    atomic_write_bytes(Path(path), buffer.getvalue().encode())


def has_protocol_rows(result: dict) -> bool:
    """Whether a row has ``min_visibility`` > 0 or dropped cameras: then the CSV holds those two columns
    (:data:`~laptnet_cli.outputs.CSV_PROTOCOL_COLUMNS`), else it keeps its columns as they were."""
    return any(row.get("min_visibility") or row.get("dropped_cameras") for row in result["rows"])


# --- reading and checking a report (laptnet verify, the demo) -----------------------------------------
def _is_count(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool) and v >= 0


def _is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _class_problems(where: str, classes, tolerance: float = JSON_TOLERANCE) -> list:
    """One ``{class: {"intersection", "union", "iou"}}`` block (spec §7): counts, and iou = I / U
    (null when U is 0)."""
    if not isinstance(classes, dict) or not classes:
        return [f"{where}: 'classes' must be a non-empty object of class -> counts"]
    problems = []
    for name, v in classes.items():
        at = f"{where}, class '{name}'"
        if not isinstance(v, dict):
            problems.append(f"{at}: not an object of intersection, union, iou")
            continue
        inter, union, iou = v.get("intersection"), v.get("union"), v.get("iou", "missing")
        if not _is_count(inter) or not _is_count(union):
            problems.append(f"{at}: intersection and union must be integers >= 0 (got {inter!r}, {union!r})")
            continue
        if inter > union:
            problems.append(f"{at}: intersection {inter} exceeds union {union}")
        if union == 0:
            if iou is not None:
                problems.append(f"{at}: iou {iou!r} where union is 0 (must be null)")
        elif not _is_number(iou):
            problems.append(f"{at}: iou {iou!r} is not a number (intersection {inter}, union {union})")
        elif abs(iou - inter / union) > tolerance:
            problems.append(f"{at}: iou {iou} is not intersection / union = {inter}/{union} = {inter / union:.6f}")
    return problems


def _row_problems(where: str, row, bands, top: str) -> list:
    problems = []
    for key in ("checkpoint", "model", "condition"):
        if not isinstance(row.get(key), str):
            problems.append(f"{where}: '{key}' must be a string (got {row.get(key)!r})")
    for key in ("scenes", "samples"):
        if not _is_count(row.get(key)):
            problems.append(f"{where}: '{key}' must be an integer >= 0 (got {row.get(key)!r})")
    classes = row.get("classes")
    found = _class_problems(where, classes)
    problems += found
    if found:
        return problems
    if row.get("samples") == 0 and any(v["union"] for v in classes.values()):
        problems.append(f"{where}: 0 samples but a non-zero union")
    if "mean_iou" in row:
        ious = [v["iou"] for v in classes.values() if v["iou"] is not None]
        expected = sum(ious) / len(ious) if ious else None
        got = row["mean_iou"]
        if expected is None and got is not None or expected is not None and (
                not _is_number(got) or abs(got - expected) > JSON_TOLERANCE):
            problems.append(f"{where}: mean_iou {got!r} is not the mean of its class IoUs ({expected!r})")
    row_bands = row.get("bands")
    if bands and row_bands is None:
        problems.append(f"{where}: no 'bands' although the report's distance_bands are {bands}")
    if row_bands is None:
        return problems
    if not isinstance(row_bands, dict):
        return problems + [f"{where}: 'bands' must be an object of band -> classes"]
    if bands is not None and list(row_bands) != list(bands):
        problems.append(f"{where}: bands {list(row_bands)} differ from the report's distance_bands {bands} ({top})")
    sums = {name: [0, 0] for name in classes}
    for band, band_classes in row_bands.items():
        at = f"{where}, band '{band}'"
        found = _class_problems(at, band_classes)
        problems += found
        if found:
            continue
        if set(band_classes) != set(classes):
            problems.append(f"{at}: classes {sorted(band_classes)} differ from the row's {sorted(classes)}")
            continue
        for name, v in band_classes.items():
            sums[name][0] += v["intersection"]
            sums[name][1] += v["union"]
    for name, (inter, union) in sums.items():  # bands are disjoint parts of the grid
        if inter > classes[name]["intersection"] or union > classes[name]["union"]:
            problems.append(f"{where}, class '{name}': its bands sum to more than the whole grid (intersection "
                            f"{inter} > {classes[name]['intersection']} or union {union} > {classes[name]['union']})")
    return problems


def _protocol_problems(at: str, row: dict) -> list:
    """A row's protocol keys (spec §5), when present: ``min_visibility`` a whole number 0-4, ``dropped_cameras``
    a list of distinct camera channels."""
    from laptnet_cli.conventions import CAMERA_CHANNELS

    problems = []
    k = row.get("min_visibility", 0)
    if isinstance(k, bool) or not isinstance(k, int) or not 0 <= k <= 4:
        problems.append(f"{at}: 'min_visibility' must be a whole number 0-4 (got {k!r})")
    cams = row.get("dropped_cameras", [])
    if not isinstance(cams, list) or len(set(map(str, cams))) != len(cams) or any(
            c not in CAMERA_CHANNELS for c in cams):
        problems.append(f"{at}: 'dropped_cameras' must be a list of distinct camera channels (got {cams!r})")
    return problems


def report_problems(report, where) -> list:
    """Every problem of an eval report's JSON (spec §7), one line each starting with ``where``."""
    if not isinstance(report, dict):
        return [f"{where}: not a JSON object (an eval report is one)"]
    if report.get("format") != FORMAT:
        return [f"{where}: not a laptnet eval report (format {report.get('format')!r}, expected '{FORMAT}')"]
    problems = []
    if report.get("format_version") != FORMAT_VERSION:
        problems.append(f"{where}: format_version {report.get('format_version')!r}, expected {FORMAT_VERSION}")
    for key in ("tool_version", "split"):
        if not isinstance(report.get(key), str):
            problems.append(f"{where}: '{key}' must be a string (got {report.get(key)!r})")
    bands = report.get("distance_bands")
    if bands is not None and not (isinstance(bands, list) and all(isinstance(b, str) for b in bands)):
        problems.append(f"{where}: 'distance_bands' must be a list of band names (got {bands!r})")
        bands = None
    rows = report.get("rows")
    if not isinstance(rows, list) or not rows:
        return problems + [f"{where}: 'rows' must be a non-empty list (got {type(rows).__name__})"]
    seen = set()
    for k, row in enumerate(rows):
        at = f"{where}: rows[{k}]"
        if not isinstance(row, dict):
            problems.append(f"{at}: not an object")
            continue
        at += f" ({row.get('checkpoint')}, {row.get('condition')})"
        problems += _row_problems(at, row, bands, "distance_bands")
        problems += _protocol_problems(at, row)
        # spec §5: a row per (checkpoint, condition, min_visibility, dropped cameras)
        key = (row.get("checkpoint"), row.get("condition"), row.get("min_visibility", 0),
               tuple(row.get("dropped_cameras") or ()))
        if key in seen:
            problems.append(f"{at}: a second row of the same checkpoint, condition, min_visibility and dropped "
                            "cameras")
        seen.add(key)
    masked = report.get("all_positive_iou_min_visibility")
    references = [("all_positive_iou", report.get("all_positive_iou"))]
    if masked is not None and not (isinstance(masked, dict) and all(
            str(k).isdigit() and 1 <= int(k) <= 4 for k in masked)):
        problems.append(f"{where}: 'all_positive_iou_min_visibility' must be an object of K (1-4) -> condition -> "
                        "class -> IoU")
    elif masked is not None:
        references += [(f"all_positive_iou_min_visibility '{k}'", v) for k, v in masked.items()]
    for label, positive in references:
        if positive is None:
            continue
        if not isinstance(positive, dict):
            problems.append(f"{where}: '{label}' must be an object of condition -> class -> IoU")
            continue
        for condition, per_class in positive.items():
            values = per_class.items() if isinstance(per_class, dict) else [("?", "not an object")]
            for name, v in values:
                if v is not None and not (_is_number(v) and 0 <= v <= 1):
                    problems.append(f"{where}: {label} '{condition}', class '{name}': {v!r} is not "
                                    "a fraction in [0, 1] or null")
    skipped = report.get("skipped")
    if skipped is not None and not isinstance(skipped, list):
        problems.append(f"{where}: 'skipped' must be a list")
    return problems + sweep_problems(report, where)


def read_report(path) -> dict:
    """The JSON of an eval report file, read here for every reader (verify, the demo); a one-line LaptnetError
    naming the file when it cannot be read or is not JSON. What it holds is :func:`report_problems`' to check."""
    import json

    path = Path(path)
    try:
        return json.loads(path.read_text())
    except (OSError, UnicodeDecodeError) as exc:
        raise LaptnetError(f"{path}: cannot read ({getattr(exc, 'strerror', None) or exc})") from None
    except ValueError as exc:
        raise LaptnetError(f"{path}: not valid JSON ({exc}); cut off or not an eval report") from None


def verify_report(path: Path) -> tuple[list, str]:
    """``laptnet verify`` of an eval report (``--report``, spec §7): its keys, and every IoU against its
    intersection and union; ``(problems, summary)``."""
    try:
        report = read_report(path)
    except LaptnetError as exc:
        return [str(exc)], ""
    problems = report_problems(report, path)
    if problems:
        return problems, ""
    rows = report["rows"]
    ckpts = list(dict.fromkeys(r["checkpoint"] for r in rows))
    conditions = list(dict.fromkeys(r["condition"] for r in rows))
    bands = report.get("distance_bands") or []
    skipped = report.get("skipped") or []
    summary = (f"{path}: laptnet-eval report of split '{report['split']}', {len(rows)} row(s) ({len(ckpts)} "
               f"checkpoint(s) x {', '.join(conditions)})" + (f", {len(bands)} range band(s)" if bands else "")
               + (f", {len(skipped)} skipped sample(s)" if skipped else "")
               + (f", {len(report['thresholds'])} threshold(s) (iou_max chosen on the split itself)"
                  if report.get("thresholds") else "")
               + "; every IoU is its intersection / union")
    return problems, summary


def verify_csv(path: Path) -> tuple[list, str]:
    """``laptnet verify`` of an eval CSV (``--csv``): its header, and every line's IoU against its intersection
    and union; ``(problems, summary)``."""
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        return [f"{path}: cannot read ({getattr(exc, 'strerror', None) or exc})"], ""
    from laptnet_cli.outputs import CSV_DECISIONS, CSV_PROTOCOL_COLUMNS, CSV_SWEEP_COLUMNS

    lines = list(csv.reader(io.StringIO(text)))
    # the base columns, then the sweep's (--thresholds, a line per decision) and the protocol's
    # (--min-visibility, --drop-cameras: spec §5's row keys)
    headers = [CSV_HEADER + "".join(extra) for extra in ((), ("," + CSV_SWEEP_COLUMNS,),
                                                        ("," + CSV_PROTOCOL_COLUMNS,),
                                                        ("," + CSV_SWEEP_COLUMNS, "," + CSV_PROTOCOL_COLUMNS))]
    if not lines or ",".join(lines[0]) not in headers:
        return [f"{path}: not a laptnet eval CSV (its first line must be '{CSV_HEADER}', then optionally "
                f"',{CSV_SWEEP_COLUMNS}' and ',{CSV_PROTOCOL_COLUMNS}')"], ""
    header = lines[0]
    problems, seen = [], set()
    for n, fields in enumerate(lines[1:], start=2):
        if not fields:
            continue
        at = f"{path}: line {n}"
        if len(fields) != len(header):
            problems.append(f"{at}: {len(fields)} fields, expected {len(header)}")
            continue
        rec = dict(zip(header, fields, strict=True))
        try:
            counts = {k: int(rec[k]) for k in ("scenes", "samples", "intersection", "union")}
            if min(counts.values()) < 0:
                raise ValueError
        except ValueError:
            problems.append(f"{at}: scenes, samples, intersection and union must be integers >= 0")
            continue
        inter, union = counts["intersection"], counts["union"]
        if inter > union:
            problems.append(f"{at}: intersection {inter} exceeds union {union}")
        if union == 0:
            if rec["iou"] != "":
                problems.append(f"{at}: iou '{rec['iou']}' where union is 0 (must be empty)")
        else:
            try:
                iou = float(rec["iou"])
            except ValueError:
                iou = math.nan
            if not abs(iou - inter / union) <= CSV_TOLERANCE:
                problems.append(f"{at}: iou '{rec['iou']}' is not intersection / union = {inter}/{union} = "
                                f"{inter / union:.6f}")
        key = (rec["checkpoint"], rec["condition"], rec["band"], rec["class"], rec.get("decision"),
               rec.get("threshold"), rec.get("min_visibility"), rec.get("dropped_cameras"))
        if "decision" in rec and (rec["decision"] not in CSV_DECISIONS or (rec["decision"] == CSV_DECISIONS[0])
                                  != (rec["threshold"] == "")):
            problems.append(f"{at}: decision '{rec['decision']}' with threshold '{rec['threshold']}' (expected "
                            f"{CSV_DECISIONS[0]} without a threshold, or {' / '.join(CSV_DECISIONS[1:])} with one)")
        if key in seen:
            problems.append(f"{at}: a second line of checkpoint {key[0]}, condition {key[1]}, band {key[2]}, "
                            f"class {key[3]}" + (f", {key[4]} {key[5]}".rstrip() if key[4] else ""))
        seen.add(key)
    if len(seen) == 0 and not problems:
        problems.append(f"{path}: no line after the header")
    summary = f"{path}: laptnet eval CSV, {len(seen)} line(s); every IoU is its intersection / union"
    return problems, summary


def csv_against_report(csv_path: Path, report_path: Path) -> list:
    """The CSV's lines carry the same counts as the report's rows (the demo writes both from one result)."""
    try:
        report = read_report(report_path)
    except LaptnetError:
        return []
    if not isinstance(report, dict) or not isinstance(report.get("rows"), list):
        return []
    expected, sweep = {}, bool(report.get("thresholds"))
    protocol = has_protocol_rows({"rows": [r for r in report["rows"] if isinstance(r, dict)]})
    for row in report["rows"]:
        keys = (str(row.get("min_visibility", 0)), ",".join(row.get("dropped_cameras") or [])) if protocol else ()
        groups = [("all", row.get("classes") or {})] + list((row.get("bands") or {}).items())
        for band, classes in groups:
            for name, v in classes.items():
                try:
                    lines = csv_lines(v, sweep)
                except (KeyError, TypeError):  # the report's own checks name it
                    lines = [("", "", v.get("intersection"), v.get("union"), None)]
                for decision, threshold, inter, union, _ in lines:
                    key = (str(row.get("checkpoint")), str(row.get("condition")), band, name,
                           *((decision, threshold) if sweep else ()), *keys)
                    expected[key] = (str(inter), str(union))
    got = {}
    for rec in csv.DictReader(io.StringIO(csv_path.read_text())):
        key = (rec["checkpoint"], rec["condition"], rec["band"], rec["class"],
               *((rec.get("decision", ""), rec.get("threshold", "")) if sweep else ()),
               *((rec.get("min_visibility", ""), rec.get("dropped_cameras", "")) if protocol else ()))
        got[key] = (rec["intersection"], rec["union"])
    problems = []
    for key in sorted(set(expected) | set(got)):
        if expected.get(key) != got.get(key):
            problems.append(f"{csv_path}: checkpoint {key[0]}, condition {key[1]}, band {key[2]}, class {key[3]}"
                            + (f", {key[4]} {key[5]}".rstrip() if len(key) > 4 else "") + ": "
                            f"{'intersection, union ' + ', '.join(got[key]) if key in got else 'no line'} where "
                            f"{report_path.name} has {', '.join(expected[key]) if key in expected else 'no row'}")
    return problems


# --- checks of the threshold sweep (laptnet verify) --------------------------------------------------------
SWEEP_TOLERANCE = JSON_TOLERANCE  # the sweep's IoUs are stored as floats in the JSON too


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
    if (not isinstance(thresholds, list) or not thresholds or not all(_is_number(t) and 0 <= t <= 1 for t in thresholds)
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
        values = [v for v in values if _is_number(v)]
        expected, got = (sum(values) / len(values) if values else None), row["mean_iou_max"]
        if (expected is None) != (got is None) or expected is not None and (
                not _is_number(got) or abs(got - expected) > SWEEP_TOLERANCE):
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
        if not _is_count(i) or not _is_count(u):
            problems.append(f"{where}: intersection and union must be integers >= 0 (got {i!r}, {u!r})")
            return problems, None
        if i > u:
            problems.append(f"{where}: intersection {i} exceeds union {u}")
        if u == 0 and iou is not None:
            problems.append(f"{where}: iou {iou!r} where union is 0 (must be null)")
        elif u and (not _is_number(iou) or abs(iou - i / u) > SWEEP_TOLERANCE):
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
        if not _is_number(got) or abs(got - best) > SWEEP_TOLERANCE:
            problems.append(f"{at}: iou_max {got!r} is not the max of its threshold IoUs ({best:.6f})")
        if got_t != first:
            problems.append(f"{at}: threshold_max {got_t!r} is not the (first) threshold of the max IoU ({first!r})")
    return problems, counts
