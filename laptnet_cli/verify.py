"""``laptnet verify OUT``: is an output whole? Every problem found, not just the first.

This module only dispatches from what OUT is to the code that owns that output's checks: the reader of a
sharded format (``problems()``), :class:`~laptnet_cli.run_folder.RunFolder`, eval/format.py (the JSON report
and its CSV), :class:`~laptnet_cli.demo.DemoFolder`; shards.py says who is writing a folder now.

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

import json
from pathlib import Path

from laptnet_cli.coverage.format import FORMAT as COVERAGE_FORMAT
from laptnet_cli.coverage.format import CoverageCounts
from laptnet_cli.demo import DEMO_KIND, DemoFolder
from laptnet_cli.depth.format import FORMAT as DEPTH_FORMAT
from laptnet_cli.depth.format import DepthMaps
from laptnet_cli.errors import LaptnetError
from laptnet_cli.eval.format import verify_csv, verify_report
from laptnet_cli.gt.format import GT_FORMAT, PACKING, PRED_FORMAT, GroundTruth
from laptnet_cli.outputs import CSV_KIND, REPORT_KIND, file_kind, folder_kind
from laptnet_cli.shards import (
    MANIFEST,
    being_written,
    is_live,
    is_unfinished,
    live_writers,
    shard_progress,
    unfinished_problems,
)

#: Format name (a sharded folder's manifest ``"format"``) -> its reader, whose ``problems()`` is the check.
READERS = {GT_FORMAT: GroundTruth, PRED_FORMAT: GroundTruth, DEPTH_FORMAT: DepthMaps, COVERAGE_FORMAT: CoverageCounts}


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
    faults = [line for line in problems if not is_live(line)]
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
        return DemoFolder(out).parts(_verify_part)
    return [_verify_folder(out)]


def _verify_part(path: Path) -> tuple[list, str]:
    """One output, a file or a folder (a part of a demo folder)."""
    return _verify_file(path) if path.is_file() else _verify_folder(path)


def _verify_folder(out: Path) -> tuple[list, str]:
    """A sharded stage's folder, or a training run; either may be being written right now."""
    from laptnet_cli.run_folder import RunFolder

    writers = live_writers(out)
    run = RunFolder(out)
    if (out / MANIFEST).exists():
        return ([being_written(out, writers, shard_progress(out))], "") if writers else _verify_sharded(out)
    if is_unfinished(out) and not run.config.exists():
        return [being_written(out, writers, shard_progress(out)) if writers else unfinished_problems(out)[0]], ""
    if run.looks_like_run():
        return ([being_written(out, writers, run.progress())], "") if writers else _verify_run(out)
    if writers:
        return [being_written(out, writers, "nothing written yet")], ""
    return [f"{out}: not a laptnet output folder (no manifest.json, no training run files, not a demo folder)"], ""


def _verify_file(path: Path) -> tuple[list, str]:
    """An eval report (JSON or CSV) by its first bytes, else a checkpoint."""
    kind = file_kind(path)
    if kind == REPORT_KIND:
        return verify_report(path)
    if kind == CSV_KIND:
        return verify_csv(path)
    try:
        with open(path, "rb") as f:
            head = f.read(4096)
    except OSError as exc:
        return [f"{path}: cannot read ({exc.strerror or exc})"], ""
    text = head.lstrip()
    if text.startswith(b"{") or text.startswith(b"[") or path.suffix.lower() == ".json":
        return verify_report(path)  # JSON that is not a whole eval report: it says why
    if path.suffix.lower() == ".csv" or text.startswith(b"checkpoint,"):
        return verify_csv(path)
    return _verify_checkpoint_file(path)


# --- sharded folders --------------------------------------------------------------------------
def _verify_sharded(out: Path) -> tuple[list, str]:
    """The reader of the manifest's format opens the folder (its manifest's keys), then lists its problems."""
    from laptnet_cli.shards import read_manifest

    where = out / MANIFEST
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
