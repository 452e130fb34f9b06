"""``laptnet verify OUT``: is an output folder whole? Every problem found, not just the first.

Readers check checksums when they open a folder, but only to refuse it; a person copying results
between machines, or a job script deciding whether to re-run a stage, needs the full answer up
front: which shard is missing or changed, whether the row counts agree, whether a run's
checkpoints load and agree with its config. Nothing is written.

Kinds, by what the folder holds: ``manifest.json`` of a sharded stage (gen-gt ``laptnet-gt``,
eval's ``laptnet-pred``, precompute-depth ``laptnet-depth``, ``laptnet-coverage``); a sharded
folder without one (unfinished); a training run (``config.json``, ``metrics.jsonl``, ``last.pt``,
``best.pt``); or a single checkpoint file.
"""

from __future__ import annotations

import json
from pathlib import Path

from laptnet_cli.coverage.format import FORMAT as COVERAGE_FORMAT
from laptnet_cli.coverage.format import CoverageCounts
from laptnet_cli.depth.format import FORMAT as DEPTH_FORMAT
from laptnet_cli.depth.format import DepthMaps
from laptnet_cli.errors import LaptnetError
from laptnet_cli.gt.format import GT_FORMAT, PRED_FORMAT, GroundTruth

#: Format name (a sharded folder's manifest ``"format"``) -> its reader, whose ``problems()`` is the check.
READERS = {GT_FORMAT: GroundTruth, PRED_FORMAT: GroundTruth, DEPTH_FORMAT: DepthMaps, COVERAGE_FORMAT: CoverageCounts}


def verify_output(out) -> tuple[list, str]:
    """``(problems, summary)`` of an output folder (or checkpoint file): one line per problem, each
    naming its file; ``summary`` is the one-line description of what was checked."""
    out = Path(out)
    if not out.exists():
        return [f"{out}: no such file or folder"], ""
    if out.is_file():
        return _verify_checkpoint_file(out)
    if (out / "manifest.json").exists():
        return _verify_sharded(out)
    from laptnet_cli.run_folder import RunFolder

    run = RunFolder(out)
    if (out / ".laptnet" / "header.json").exists() and not run.config.exists():
        return _unfinished_sharded(out), ""
    if run.looks_like_run():
        return _verify_run(out)
    return [f"{out}: not a laptnet output folder (no manifest.json, no training run files)"], ""


def print_verification(out, console) -> bool:
    """Print the problems (one line each) and a closing line; True when there were none."""
    problems, summary = verify_output(out)
    for line in problems:
        console.print(line, markup=False, highlight=False, soft_wrap=True)
    if problems:
        console.print(f"{len(problems)} problem(s) in {out}", markup=False, highlight=False, soft_wrap=True)
        return False
    console.print(f"ok: {summary}", markup=False, highlight=False, soft_wrap=True)
    return True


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
    summary = (f"{out}: {fmt}, {manifest['rows']} rows in {len(manifest['shards'])} shard(s), checksums and row "
               f"counts match{note}")
    return problems, summary


def _unfinished_sharded(out: Path) -> list:
    records = sorted((out / ".laptnet").glob("part-*.json"))
    shards = sorted(out.glob("part-*"))
    return [f"{out / 'manifest.json'}: missing; the folder is unfinished ({len(records)} shard(s) recorded done, "
            f"{len(shards)} shard file(s)); run the same command again to finish it"]


# --- training runs ----------------------------------------------------------------------------
def _verify_run(run: Path) -> tuple[list, str]:
    """What :meth:`RunFolder.report` finds: config, metrics, checkpoints and their agreement."""
    from laptnet_cli.run_folder import RunFolder

    return RunFolder(run).report()


def _verify_checkpoint_file(path: Path) -> tuple[list, str]:
    from laptnet_cli.run_folder import load_or_note

    problems = []
    ckpt = load_or_note(path, problems)
    if ckpt is None:
        return problems, ""
    grid = ckpt["grid"]
    return problems, (f"{path}: checkpoint of {ckpt.get('model')} at step {ckpt['step']}, classes "
                      f"{', '.join(ckpt['classes'])}, grid x {grid.get('xbound')} y {grid.get('ybound')}")
