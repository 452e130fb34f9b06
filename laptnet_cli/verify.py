"""``laptnet verify OUT``: is an output whole? Every problem found, not just the first.

Readers check checksums when they open a folder, but only to refuse it; a person copying results
between machines, or a job script deciding whether to re-run a stage, needs the full answer up
front: which shard is missing or changed, whether the row counts agree, whether a run's
checkpoints load and agree with its config, whether a report's IoUs re-sum. Nothing is written.

Kinds, by what OUT holds: ``manifest.json`` of a sharded stage (gen-gt ``laptnet-gt``, eval's
``laptnet-pred``, precompute-depth ``laptnet-depth``, ``laptnet-coverage``); a sharded folder
without one (unfinished); a training run (``config.json``, ``metrics.jsonl``, ``last.pt``,
``best.pt``); a ``laptnet demo`` folder (each of its parts); an eval report (JSON ``laptnet-eval``
or its CSV); or a single checkpoint file. A run or sharded folder whose lock (``.laptnet/lock*``,
:class:`laptnet_cli.shards.OutputLock`) is held by a live process is reported as being written by
that process, not as unfinished.
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
from pathlib import Path

from laptnet_cli.coverage.format import FORMAT as COVERAGE_FORMAT
from laptnet_cli.coverage.format import CoverageCounts
from laptnet_cli.demo import DEMO_KIND, EVALUATED
from laptnet_cli.depth.format import FORMAT as DEPTH_FORMAT
from laptnet_cli.depth.format import DepthMaps
from laptnet_cli.errors import LaptnetError
from laptnet_cli.gt.format import GT_FORMAT, PACKING, PRED_FORMAT, GroundTruth
from laptnet_cli.outputs import CSV_HEADER, CSV_KIND, REPORT_KIND, STATE_DIR, file_kind, folder_kind

#: Format name (a sharded folder's manifest ``"format"``) -> its reader, whose ``problems()`` is the check.
READERS = {GT_FORMAT: GroundTruth, PRED_FORMAT: GroundTruth, DEPTH_FORMAT: DepthMaps, COVERAGE_FORMAT: CoverageCounts}
#: The eval report's format (spec §7) and the version of it this tool writes.
REPORT_FORMAT, REPORT_VERSION = REPORT_KIND, 1
#: How far a stored IoU may be from intersection / union: JSON keeps a float exactly (a rounding slack
#: only), the CSV six decimals.
JSON_TOLERANCE, CSV_TOLERANCE = 1e-9, 5.1e-7


def verify_output(out) -> tuple[list, str]:
    """``(problems, summary)`` of an output (folder, report or checkpoint file): one line per problem,
    each naming its file; ``summary`` is the one-line description of what was checked."""
    problems, summary = [], ""
    for part_problems, part_summary in _verify_parts(Path(out)):
        problems += part_problems
        summary = part_summary
    return problems, summary


def print_verification(out, console) -> bool:
    """Print the problems (one line each) and a closing line; True when there were none. A demo folder
    gets one line per part (its problems, or ``ok: ...``) before the closing line."""
    out = Path(out)
    parts = _verify_parts(out)

    def say(line):
        console.print(line, markup=False, highlight=False, soft_wrap=True)

    problems = []
    for k, (part_problems, summary) in enumerate(parts):
        for line in part_problems:
            say(line)
        problems += part_problems
        if len(parts) > 1 and k < len(parts) - 1 and not part_problems:
            say(f"ok: {summary}")
    faults = [line for line in problems if not _is_live(line)]
    if faults:
        say(f"{len(faults)} problem(s) in {out}")
        return False
    if problems:  # only outputs in progress: their lines say so
        if len(parts) > 1:
            say(f"{out}: {len(problems)} part(s) being written; nothing wrong found in the rest")
        return False
    say(f"ok: {parts[-1][1]}")
    return True


def _verify_parts(out: Path) -> list:
    """``[(problems, summary)]``: one entry for most outputs; for a demo folder one per part, then the
    folder's own closing entry."""
    if not out.exists():
        return [([f"{out}: no such file or folder"], "")]
    if out.is_file():
        return [_verify_file(out)]
    if folder_kind(out) == DEMO_KIND:
        return _verify_demo(out)
    return [_verify_folder(out)]


def _verify_folder(out: Path) -> tuple[list, str]:
    """A sharded stage's folder, or a training run; either may be being written right now."""
    from laptnet_cli.run_folder import RunFolder

    writers = live_writers(out)
    run = RunFolder(out)
    if (out / "manifest.json").exists():
        if writers:
            return [_being_written(out, writers, _sharded_progress(out))], ""
        return _verify_sharded(out)
    if (out / STATE_DIR / "header.json").exists() and not run.config.exists():
        if writers:
            return [_being_written(out, writers, _sharded_progress(out))], ""
        return _unfinished_sharded(out), ""
    if run.looks_like_run():
        if writers:
            return [_being_written(out, writers, _run_progress(run))], ""
        return _verify_run(out)
    if writers:
        return [_being_written(out, writers, "nothing written yet")], ""
    return [f"{out}: not a laptnet output folder (no manifest.json, no training run files, not a demo folder)"], ""


def _verify_file(path: Path) -> tuple[list, str]:
    """An eval report (JSON or CSV) by its first bytes, else a checkpoint."""
    kind = file_kind(path)
    if kind == REPORT_KIND:
        return verify_report(path)
    if kind == CSV_KIND:
        return verify_report_csv(path)
    try:
        with open(path, "rb") as f:
            head = f.read(4096)
    except OSError as exc:
        return [f"{path}: cannot read ({exc.strerror or exc})"], ""
    text = head.lstrip()
    if text.startswith(b"{") or text.startswith(b"[") or path.suffix.lower() == ".json":
        return verify_report(path)  # JSON that is not a whole eval report: it says why
    if path.suffix.lower() == ".csv" or text.startswith(b"checkpoint,"):
        return verify_report_csv(path)
    return _verify_checkpoint_file(path)


# --- being written ----------------------------------------------------------------------------
def live_writers(folder) -> list:
    """The pids of the live processes holding a lock of ``folder`` (``.laptnet/lock``, and in a job
    array ``.laptnet/lock-job-I-of-N``), from the pid each exclusive lock file holds. A lock counts
    as held when the kernel lists it (``/proc/locks``); where that table cannot be read, when the pid
    it names is alive. A lock file left by a process that ended (it is never deleted) names no writer."""
    state = Path(folder) / STATE_DIR
    try:
        locks = sorted(p for p in state.iterdir() if p.name.startswith("lock") and p.is_file())
    except OSError:
        return []
    if not locks:
        return []
    table = _kernel_locks()
    pids = []
    for lock in locks:
        try:
            inode = lock.stat().st_ino
            text = lock.read_text(errors="replace").strip()
        except OSError:
            continue
        written = int(text) if text.isdigit() else None
        if table is not None:
            holders = table.get(inode, [])
            if not holders:
                continue
            pid = written if written in holders else holders[0]
        else:
            if written is None or not _alive(written):
                continue
            pid = written
        if pid not in pids:
            pids.append(pid)
    return pids


def _kernel_locks() -> dict | None:
    """``{inode: [pid, ...]}`` of the FLOCK locks the kernel lists (Linux ``/proc/locks``); None when
    that table cannot be read (another system)."""
    try:
        text = Path("/proc/locks").read_text()
    except OSError:
        return None
    table = {}
    for line in text.splitlines():
        fields = line.split()
        # "1: FLOCK  ADVISORY  WRITE 27157 fe:00:2146321 0 EOF" ("->" marks a waiter: not a holder)
        if len(fields) < 6 or fields[1] != "FLOCK" or "->" in fields[:2]:
            continue
        try:
            pid, inode = int(fields[4]), int(fields[5].rsplit(":", 1)[1])
        except (ValueError, IndexError):
            continue
        table.setdefault(inode, []).append(pid)
    return table


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process: alive
        return True
    except OSError:
        return False
    return True


def _being_written(out: Path, pids: list, progress: str) -> str:
    who = ", ".join(str(p) for p in pids)
    return (f"{out}{LIVE_MARK}{'s' if len(pids) > 1 else ''} {who} ({progress}); not checked: run laptnet "
            "verify again when it has ended")


def _sharded_progress(out: Path) -> str:
    header = _read_json(out / STATE_DIR / "header.json")
    fmt = header.get("format") if isinstance(header, dict) else None
    done = len(list((out / STATE_DIR).glob("part-*.json")))
    return f"{fmt or 'sharded output'}, {done} shard(s) recorded done so far"


def _run_progress(run) -> str:
    """``training run, step 120 of 500 in metrics.jsonl``: what a running train has logged, read leniently."""
    steps = []
    try:
        for text in run.metrics.read_text(errors="replace").splitlines():
            try:
                line = json.loads(text)
            except ValueError:
                continue
            if isinstance(line, dict) and isinstance(line.get("step"), int):
                steps.append(line["step"])
    except OSError:
        pass
    info = _read_json(run.config)
    total = info.get("total_steps") if isinstance(info, dict) else None
    if not steps:
        return "training run, no metrics line yet"
    return f"training run, step {max(steps)}" + (f" of {total}" if isinstance(total, int) else "") + \
        " in metrics.jsonl so far"


def _read_json(path: Path):
    try:
        return json.loads(Path(path).read_text())
    except (OSError, ValueError, UnicodeDecodeError):
        return None


# --- sharded folders --------------------------------------------------------------------------
def _verify_sharded(out: Path) -> tuple[list, str]:
    """The reader of the manifest's format opens the folder (its manifest's keys), then lists its problems."""
    from laptnet_cli.shards import read_manifest

    where = out / "manifest.json"
    try:
        fmt = json.loads(where.read_bytes()).get("format")
    except (ValueError, AttributeError, OSError):
        fmt = None
    if not isinstance(fmt, str) or fmt not in READERS:
        try:
            read_manifest(out, GT_FORMAT)  # a manifest that is not JSON, or not an object, says so
        except LaptnetError as exc:
            return [str(exc) if fmt is None else f"{where}: unknown format '{fmt}'"], ""
    try:
        reader = READERS[fmt].open(out, verify=False, expected_format=fmt)
    except LaptnetError as exc:
        return [str(exc)], ""
    problems, manifest = reader.problems(), reader.manifest
    skipped = manifest.get("skipped") or []
    note = f"; {len(skipped)} sample(s) skipped by --on-error skip (manifest 'skipped')" if skipped else ""
    packing = f" ({reader.packing})" if getattr(reader, "packing", None) not in (None, PACKING) else ""
    summary = (f"{out}: {fmt}{packing}, {manifest['rows']} rows in {len(manifest['shards'])} shard(s), checksums and "
               f"row counts match{note}")
    return problems, summary


def _unfinished_sharded(out: Path) -> list:
    records = sorted((out / STATE_DIR).glob("part-*.json"))
    shards = sorted(out.glob("part-*"))
    return [f"{out / 'manifest.json'}: missing; the folder is unfinished ({len(records)} shard(s) recorded done, "
            f"{len(shards)} shard file(s)); run the same command again to finish it"]


# --- training runs and checkpoints ------------------------------------------------------------
def _verify_run(run: Path) -> tuple[list, str]:
    """What :meth:`RunFolder.report` finds: config, metrics, checkpoints and their agreement."""
    from laptnet_cli.run_folder import RunFolder

    return RunFolder(run).report(check=train_config_problems)


def train_config_problems(path: Path, ckpt: dict) -> list:
    """A checkpoint's ``train_config`` (what ``--resume`` reads) against today's TrainConfig; load_checkpoint
    leaves it alone, so that eval and viz take a checkpoint whose training options this tool has since
    changed."""
    from laptnet_cli.train.config import TrainConfig

    if ckpt.get("train_config") is None:
        return []
    try:
        TrainConfig.from_dict(ckpt["train_config"])
    except (LaptnetError, TypeError, ValueError, AttributeError) as exc:
        return [f"{path}: train_config: {exc} (--resume refuses it; eval and viz take the checkpoint)"]
    return []


def _verify_checkpoint_file(path: Path) -> tuple[list, str]:
    from laptnet_cli.run_folder import load_or_note

    problems = []
    ckpt = load_or_note(path, problems, train_config_problems)
    if ckpt is None:
        return problems, ""
    grid = ckpt["grid"]
    return problems, (f"{path}: checkpoint of {ckpt.get('model')} at step {ckpt['step']}, classes "
                      f"{', '.join(ckpt['classes'])}, grid x {grid.get('xbound')} y {grid.get('ybound')}")


# --- eval reports -----------------------------------------------------------------------------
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


def report_problems(report, where) -> list:
    """Every problem of an eval report's JSON (spec §7), one line each starting with ``where``."""
    if not isinstance(report, dict):
        return [f"{where}: not a JSON object (an eval report is one)"]
    if report.get("format") != REPORT_FORMAT:
        return [f"{where}: not a laptnet eval report (format {report.get('format')!r}, expected '{REPORT_FORMAT}')"]
    problems = []
    if report.get("format_version") != REPORT_VERSION:
        problems.append(f"{where}: format_version {report.get('format_version')!r}, expected {REPORT_VERSION}")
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
        key = (row.get("checkpoint"), row.get("condition"))
        if key in seen:
            problems.append(f"{at}: a second row of the same checkpoint and condition")
        seen.add(key)
    positive = report.get("all_positive_iou")
    if positive is not None:
        if not isinstance(positive, dict):
            problems.append(f"{where}: 'all_positive_iou' must be an object of condition -> class -> IoU")
        else:
            for condition, per_class in positive.items():
                values = per_class.items() if isinstance(per_class, dict) else [("?", "not an object")]
                for name, v in values:
                    if v is not None and not (_is_number(v) and 0 <= v <= 1):
                        problems.append(f"{where}: all_positive_iou '{condition}', class '{name}': {v!r} is not "
                                        "a fraction in [0, 1] or null")
    skipped = report.get("skipped")
    if skipped is not None and not isinstance(skipped, list):
        problems.append(f"{where}: 'skipped' must be a list")
    from laptnet_cli.eval.report import sweep_problems

    return problems + sweep_problems(report, where)


def verify_report(path: Path) -> tuple[list, str]:
    """An eval report (``--report``, spec §7): its keys, and every IoU against its intersection and union."""
    try:
        report = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError) as exc:
        return [f"{path}: cannot read ({getattr(exc, 'strerror', None) or exc})"], ""
    except ValueError as exc:
        return [f"{path}: not valid JSON ({exc}); cut off or not an eval report"], ""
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


def verify_report_csv(path: Path) -> tuple[list, str]:
    """An eval CSV (``--csv``): its header, and every line's IoU against its intersection and union."""
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        return [f"{path}: cannot read ({getattr(exc, 'strerror', None) or exc})"], ""
    from laptnet_cli.outputs import CSV_DECISIONS, CSV_SWEEP_COLUMNS

    lines = list(csv.reader(io.StringIO(text)))
    header = CSV_HEADER.split(",")
    if lines and lines[0] == header + CSV_SWEEP_COLUMNS.split(","):
        header = lines[0]  # a threshold sweep's CSV: a line per decision
    if not lines or lines[0] != header:
        return [f"{path}: not a laptnet eval CSV (its first line must be '{CSV_HEADER}', or that and "
                f"',{CSV_SWEEP_COLUMNS}')"], ""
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
               rec.get("threshold"))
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


def _csv_against_report(csv_path: Path, report_path: Path) -> list:
    """The CSV's lines carry the same counts as the report's rows (the demo writes both from one result)."""
    report = _read_json(report_path)
    if not isinstance(report, dict) or not isinstance(report.get("rows"), list):
        return []
    from laptnet_cli.eval.report import csv_lines

    expected, sweep = {}, bool(report.get("thresholds"))
    for row in report["rows"]:
        groups = [("all", row.get("classes") or {})] + list((row.get("bands") or {}).items())
        for band, classes in groups:
            for name, v in classes.items():
                try:
                    lines = csv_lines(v, sweep)
                except (KeyError, TypeError):  # the report's own checks name it
                    lines = [("", "", v.get("intersection"), v.get("union"), None)]
                for decision, threshold, inter, union, _ in lines:
                    key = (str(row.get("checkpoint")), str(row.get("condition")), band, name,
                           *((decision, threshold) if sweep else ()))
                    expected[key] = (str(inter), str(union))
    got = {}
    for rec in csv.DictReader(io.StringIO(csv_path.read_text())):
        key = (rec["checkpoint"], rec["condition"], rec["band"], rec["class"],
               *((rec.get("decision", ""), rec.get("threshold", "")) if sweep else ()))
        got[key] = (rec["intersection"], rec["union"])
    problems = []
    for key in sorted(set(expected) | set(got)):
        if expected.get(key) != got.get(key):
            problems.append(f"{csv_path}: checkpoint {key[0]}, condition {key[1]}, band {key[2]}, class {key[3]}"
                            + (f", {key[4]} {key[5]}".rstrip() if len(key) > 4 else "") + ": "
                            f"{'intersection, union ' + ', '.join(got[key]) if key in got else 'no line'} where "
                            f"{report_path.name} has {', '.join(expected[key]) if key in expected else 'no row'}")
    return problems


# --- the demo folder --------------------------------------------------------------------------
#: The parts of a ``laptnet demo --out DIR`` folder (laptnet_cli/demo.py, docs/demo.md), in stage order.
DEMO_DATA, DEMO_GT, DEMO_DEPTH, DEMO_RUNS = "data", "gt", "depth", "runs"
DEMO_REPORT, DEMO_CSV, DEMO_VIZ = "report.json", "report.csv", "viz"
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
#: What a line of an output in progress says after its path (:func:`_being_written`).
LIVE_MARK = ": being written by pid"


def _verify_demo(out: Path) -> list:
    """Each part the demo folder holds, checked as ``laptnet verify PART`` would; a part not there is one
    problem (the demo stopped before that stage: run it again to finish), unless an earlier part is
    being written now (the demo is running: later parts come after it)."""
    again = f"run laptnet demo --out {out} again to finish it"
    parts, live = [], False

    def add(part):
        nonlocal live
        parts.append(part)
        live = live or any(_is_live(line) for line in part[0])
        return part

    def missing(path: Path, stage: str):
        if not live:
            add(([f"{path}: missing (the demo stopped before {stage}; {again})"], ""))

    settings = _read_json(out / "demo.json")
    if not isinstance(settings, dict):
        add(([f"{out / 'demo.json'}: missing or not JSON (the demo's seed and size)"], ""))
    data = out / DEMO_DATA
    if data.is_dir():
        add(_verify_demo_data(data, again))
    else:
        missing(data, "synth")
    for name, stage in ((DEMO_GT, "gen-gt"), (DEMO_DEPTH, "precompute-depth")):
        folder = out / name
        if folder.is_dir():
            add(_verify_folder(folder))
        else:
            missing(folder, stage)
    runs_dir = out / DEMO_RUNS
    runs = sorted(p for p in runs_dir.iterdir() if p.is_dir()) if runs_dir.is_dir() else []
    for run in runs:
        add(_verify_folder(run))
    if not runs:
        missing(runs_dir, "training")
    report, table = out / DEMO_REPORT, out / DEMO_CSV
    report_part = add(_verify_file(report)) if report.is_file() else missing(report, "eval")
    table_part = add(_verify_file(table)) if table.is_file() else missing(table, "eval")  # None when missing
    if report_part and table_part and not report_part[0] and not table_part[0]:
        add((_csv_against_report(table, report), f"{table}: the same counts as {DEMO_REPORT}"))
    if report_part and not report_part[0] and not live:
        add(_report_against_runs(report, runs))
    viz = out / DEMO_VIZ
    if viz.is_dir():
        add(_verify_pictures(viz, again))
    else:
        missing(viz, "its pictures")
    checked = sum(1 for _, summary in parts if summary)
    size = f" ({settings.get('size')} size, seed {settings.get('seed')})" if isinstance(settings, dict) else ""
    parts.append(([], f"{out}: laptnet demo folder{size}, {checked} check(s) of its parts, all whole"))
    return parts


def _is_live(line: str) -> bool:
    """A line of :func:`_being_written` (a part in progress, not a fault)."""
    return LIVE_MARK in line


def _verify_demo_data(data: Path, again: str) -> tuple[list, str]:
    """The synthetic dataset: finished (its stamp) and its tables there; files are not re-read one by one."""
    if not data.is_dir():
        return [f"{data}: missing (the demo stopped before synth; {again})"], ""
    if not (data / ".laptnet-demo-complete").is_file():
        return [f"{data}: the synthetic dataset is unfinished (no .laptnet-demo-complete stamp; {again})"], ""
    versions = [p for p in sorted(data.iterdir()) if p.is_dir() and (p / "scene.json").is_file()]
    if not versions:
        return [f"{data}: no table folder (a folder with scene.json) in the synthetic dataset"], ""
    problems, counts = [], {}
    for table in ("scene", "sample", "sample_data"):
        where = versions[0] / f"{table}.json"
        rows = _read_json(where)
        if not isinstance(rows, list):
            problems.append(f"{where}: missing or not a JSON list")
        else:
            counts[table] = len(rows)
    summary = (f"{data}: synthetic dataset {versions[0].name}, {counts.get('scene')} scenes, {counts.get('sample')} "
               f"samples (tables read; images and LiDAR files not re-read)")
    return problems, summary


def _report_against_runs(report: Path, runs: list) -> tuple[list, str]:
    """Each row's checkpoint is the file of a run there that the demo evaluates (:data:`EVALUATED`: last.pt), of the
    step the row says (a report made from the current checkpoints, as the demo keeps it)."""
    from laptnet_cli.checkpoint import load_checkpoint

    data = _read_json(report)
    steps = {}
    for run in runs:
        try:
            steps[run / EVALUATED] = int(load_checkpoint(run / EVALUATED, check_weights=False)["step"])
        except (LaptnetError, TypeError, ValueError, KeyError):
            continue
    problems = []
    for k, row in enumerate(data["rows"]):
        path = Path(row["checkpoint"])
        # by path, else by runs/<model>/last.pt: a demo folder copied elsewhere keeps its reports
        match = next((p for p in steps if p.resolve() == path.resolve()), None) or next(
            (p for p in steps if p.parts[-3:] == path.parts[-3:]), None)
        if match is None:
            where = runs[0].parent if runs else "runs"
            problems.append(f"{report}: rows[{k}] is of {path}, not a {EVALUATED} of {where}")
        elif isinstance(row.get("step"), int) and row["step"] != steps[match]:
            problems.append(f"{report}: rows[{k}] is of step {row['step']} of {match}, which is now at step "
                            f"{steps[match]} (stale: run laptnet demo again to re-evaluate)")
    return problems, f"{report}: its rows are of the runs' current {EVALUATED}"


def _verify_pictures(viz: Path, again: str) -> tuple[list, str]:
    if not viz.is_dir():
        return [f"{viz}: missing (the demo stopped before its pictures; {again})"], ""
    pictures = sorted(viz.glob("*.png"))
    if not pictures:
        return [f"{viz}: no picture (*.png) ({again})"], ""
    problems = []
    for path in pictures:
        try:
            with open(path, "rb") as f:
                head = f.read(len(PNG_SIGNATURE))
        except OSError as exc:
            problems.append(f"{path}: cannot read ({exc.strerror or exc})")
            continue
        if head != PNG_SIGNATURE or path.stat().st_size < 64:
            problems.append(f"{path}: not a whole PNG file")
    return problems, f"{viz}: {len(pictures)} PNG picture(s)"
