"""Where a command may write (spec §8): the one rule every writing command goes through.

A command writes only into (a) a folder that does not exist or is empty, or (b) a folder of its own
kind: one that a laptnet command of the same kind wrote (its format or run marker). ``--overwrite``
replaces only (b). An output that is, holds or lies inside one of the same command's inputs is
refused. Every refusal happens before a file is touched, and says what the folder holds and what to
do. Why one module: five commands once each had a rule of their own, and three of them deleted or
overwrote data that the user never asked to lose (a GT folder replaced by eval's predictions, a
folder of notes emptied by ``synth --overwrite``, a user's ``best.pt`` beside a run).

Kinds are the format names of the spec (``laptnet-gt``, ``laptnet-depth``, ``laptnet-coverage``,
``laptnet-pred``) read from a folder's manifest or run header, and, for the folders that have no
format, the marker ``.laptnet/kind.json`` that the command writes when it claims the folder
(``laptnet-run``, ``laptnet-synth``, ``laptnet-demo``, ``laptnet-viz``, ``laptnet-pred-set``).
"""

from __future__ import annotations

import json
import os
from pathlib import Path

from laptnet_cli.errors import LaptnetError

STATE_DIR = ".laptnet"
KIND_FILE = "kind.json"

#: Every folder kind, named once here (the writers import theirs): the sharded formats' manifest "format"
#: (spec §3, §4, §6, §7), then the kinds recorded in ``.laptnet/kind.json`` (spec §8).
GT_KIND, DEPTH_KIND, COVERAGE_KIND, PRED_KIND = "laptnet-gt", "laptnet-depth", "laptnet-coverage", "laptnet-pred"
PRED_SET_KIND, RUN_KIND, SYNTH_KIND = "laptnet-pred-set", "laptnet-run", "laptnet-synth"
DEMO_KIND, VIZ_KIND = "laptnet-demo", "laptnet-viz"
#: What each kind is, in a user's words (the refusals name it).
KINDS = {
    GT_KIND: "gen-gt output",
    DEPTH_KIND: "precompute-depth output",
    COVERAGE_KIND: "coverage output",
    PRED_KIND: "eval --save-predictions output",
    PRED_SET_KIND: "eval --save-predictions output of several checkpoints",
    RUN_KIND: "training run",
    SYNTH_KIND: "synthetic dataset written by laptnet synth",
    DEMO_KIND: "laptnet demo folder",
    VIZ_KIND: "laptnet viz pictures",
}

#: The files of a kind that holds single files: what their first bytes must be.
#: The kinds of output files (eval's --report and --csv), as :func:`file_kind` names them.
REPORT_KIND, CSV_KIND = "laptnet-eval", "laptnet-eval-csv"
FILE_KINDS = {REPORT_KIND: "a laptnet eval JSON report", CSV_KIND: "a laptnet eval CSV"}
CSV_HEADER = "checkpoint,model,condition,band,scenes,samples,class,intersection,union,iou"
#: The CSV's last columns when the report holds a threshold sweep (``--thresholds``): which decision a line counts
#: (:data:`CSV_DECISIONS`) and its threshold.
CSV_SWEEP_COLUMNS = "decision,threshold"
#: The CSV's last columns when a row has ``--min-visibility`` K > 0 or dropped cameras (spec §5's row keys): K, and
#: the dropped cameras comma-separated ("" for none).
CSV_PROTOCOL_COLUMNS = "min_visibility,dropped_cameras"
#: ``decision`` of a sweep CSV's lines: the default (logit > 0), one threshold, the max over them (chosen on the
#: evaluated split itself).
CSV_DECISIONS = ("logit>0", "threshold", "max-on-evaluated-split")


def _read_json(path: Path):
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError, UnicodeDecodeError):
        return None


def folder_kind(folder) -> str | None:
    """The laptnet kind of ``folder`` (a key of :data:`KINDS`), or None when no laptnet command wrote it."""
    folder = Path(folder)
    state = folder / STATE_DIR
    marker = _read_json(state / KIND_FILE)
    if isinstance(marker, dict) and marker.get("kind") in KINDS:
        return marker["kind"]
    for path in (folder / "manifest.json", state / "header.json"):
        record = _read_json(path)
        fmt = record.get("format") if isinstance(record, dict) else None
        if isinstance(fmt, str) and fmt.startswith("laptnet-"):
            return fmt
    # Folders written before the marker existed: a run's config.json, the demo's settings, its data stamp.
    config = _read_json(folder / "config.json")
    if isinstance(config, dict) and "model_config" in config and "config" in config:
        return RUN_KIND
    if state.is_dir() and ((folder / "last.pt").exists() or (folder / "metrics.jsonl").exists()):
        return RUN_KIND
    demo = _read_json(folder / "demo.json")
    if isinstance(demo, dict) and set(demo) == {"seed", "size"}:
        return DEMO_KIND
    if (folder / ".laptnet-demo-complete").is_file():
        return SYNTH_KIND
    return None


def _only_locks(state: Path) -> bool:
    try:
        return all(p.name.startswith("lock") or p.name == KIND_FILE for p in state.iterdir())
    except OSError:
        return False


def is_empty(folder) -> bool:
    """Nothing in ``folder`` but, at most, lock files and a kind marker (a run that stopped before
    writing anything): such a folder holds no data and may be claimed by any command."""
    entries = list(Path(folder).iterdir())
    return all(e.name == STATE_DIR and e.is_dir() and _only_locks(e) for e in entries)


def _dataset_version(folder: Path) -> str | None:
    try:
        for child in sorted(folder.iterdir()):
            if child.is_dir() and (child / "scene.json").is_file() and (child / "sample.json").is_file():
                return child.name
    except OSError:
        pass
    return None


def describe(folder) -> str:
    """What ``folder`` holds, for a refusal: 'a laptnet-gt folder (gen-gt output)', 'a nuScenes-format
    dataset (v1.0-mini)', '3 files that no laptnet command wrote (notes.txt, .bashrc, sub/)'."""
    folder = Path(folder)
    kind = folder_kind(folder)
    if kind is not None:
        return f"a {kind} folder ({KINDS.get(kind, 'laptnet output')})"
    version = _dataset_version(folder)
    if version is not None:
        return f"a nuScenes-format dataset ({version})"
    names = sorted(e.name + ("/" if e.is_dir() else "") for e in folder.iterdir())
    shown = ", ".join(names[:3]) + (", ..." if len(names) > 3 else "")
    return f"{len(names)} file{'s' if len(names) != 1 else ''} that no laptnet command wrote ({shown})"


def _resolved(path) -> Path:
    return Path(os.path.abspath(Path(path).expanduser())).resolve()


def check_output_path(path, option: str, folder: bool = True) -> Path:
    """Refuse, before any work, an output that cannot be made: a file where a folder is wanted (or a
    folder where a file is), a path under a regular file, or a place that is not writable."""
    path = Path(path).expanduser()
    if path.exists():
        if folder and not path.is_dir():
            raise LaptnetError(f"{option}: {path} exists and is not a folder")
        if not folder and path.is_dir():
            raise LaptnetError(f"{option}: {path} is a folder; give a file name")
        return path
    parent = path.absolute().parent
    while not parent.exists():
        parent = parent.parent
    if not parent.is_dir():
        raise LaptnetError(f"{option}: cannot create {path}: {parent} is a file, not a folder")
    if not os.access(parent, os.W_OK):
        raise LaptnetError(f"{option}: cannot create {path}: {parent} is not writable")
    return path


def check_not_input(out, option: str, inputs, inside_runs: bool = False) -> Path:
    """Refuse an output that is, holds or lies inside one of ``inputs`` ((option, path) pairs, None
    paths ignored): writing there would change what the command is reading.

    The one exception (spec §8): with ``inside_runs`` (eval's report and CSV, viz's pictures) an
    output may lie inside an input given as a triple (option, path, own_name), a training run
    folder whose layout ``own_name(first part of the relative path)`` tells (RunFolder.own_name),
    unless it lands on one of those names."""
    target = _resolved(out)
    for entry in inputs:
        name, path = entry[0], entry[1]
        own_name = entry[2] if len(entry) > 2 else None
        if path is None:
            continue
        source = _resolved(path)
        if target == source:
            relation = "is"
        elif source in target.parents:
            relation = "lies inside"
            first = target.relative_to(source).parts[0]
            if inside_runs and own_name is not None:
                if not own_name(first):
                    continue
                raise LaptnetError(
                    f"{option} {out}: {first} is a name of the run folder's own layout ({name} {path}); a report "
                    f"or pictures may go inside it under another name, e.g. eval.json or viz/ (nothing was written)"
                )
        elif target in source.parents:
            relation = "holds"
        else:
            continue
        raise LaptnetError(
            f"{option} {out}: {relation} {name} {path}, an input of this command; choose another {option} outside "
            "its inputs (nothing was written)"
        )
    return target


def check_output_folder(out, kind: str, option: str = "--out", inputs=(), overwrite: bool = False,
                        command: str | None = None, inside_runs: bool = False) -> Path:
    """Refuse, before anything is written, an output folder this command may not write (module
    docstring); returns its absolute path. ``overwrite`` only changes the advice of a refusal: it
    never makes another kind's folder writable. ``inside_runs``: see :func:`check_not_input`."""
    path = check_output_path(out, option)
    check_not_input(path, option, inputs, inside_runs)
    path = path.absolute()
    if not path.is_dir() or is_empty(path):
        return path
    found = folder_kind(path)
    if found == kind:
        return path
    who = command or KINDS.get(kind, "this command").split(" output")[0]
    flag = " (--overwrite replaces only such a folder)" if overwrite or found is not None else ""
    raise LaptnetError(
        f"{option} {out}: holds {describe(path)}; {who} writes only into a new or empty folder or a {kind} "
        f"folder{flag}; choose a new or empty {option} (nothing was written)"
    )


def mark_folder(folder, kind: str) -> None:
    """Record ``kind`` in ``folder/.laptnet/kind.json`` (for kinds without a format in a manifest)."""
    state = Path(folder) / STATE_DIR
    state.mkdir(parents=True, exist_ok=True)
    marker = state / KIND_FILE
    if not marker.exists():  # written whole under another name, then renamed: never a torn marker
        tmp = state / f".{KIND_FILE}.tmp-{os.getpid()}"
        tmp.write_text(json.dumps({"kind": kind}) + "\n")
        os.replace(tmp, marker)


def file_kind(path) -> str | None:
    """The kind of an existing output file (a key of :data:`FILE_KINDS`), or None."""
    path = Path(path)
    try:
        with open(path, "rb") as f:
            head = f.read(1 << 16)
    except OSError:
        return None
    text = head.decode("utf-8", errors="replace")
    if text.splitlines()[:1] == [CSV_HEADER] or text.startswith(CSV_HEADER + ","):  # more columns: the sweep's
        return CSV_KIND
    record = _read_json(path) if text.lstrip().startswith("{") else None
    if isinstance(record, dict) and record.get("format") == REPORT_KIND:
        return REPORT_KIND
    return None


def check_output_file(path, kind: str, option: str, inputs=(), inside_runs: bool = False) -> Path:
    """Refuse a file output that lies inside an input or replaces a file laptnet did not write as
    ``kind``; its missing parent folders are made when it is written. ``inside_runs``: see
    :func:`check_not_input`."""
    target = check_output_path(path, option, folder=False)
    check_not_input(target, option, inputs, inside_runs)
    if target.exists():
        found = file_kind(target)
        if found != kind:
            raise LaptnetError(
                f"{option} {path}: exists and is not {FILE_KINDS[kind]} (laptnet replaces only its own); "
                f"choose another {option} (nothing was written)"
            )
    return target.absolute()


# --- laptnet export: a model file and its JSON sidecar ---------------------------------------------
#: The format of the sidecar ``FILE.json`` that ``laptnet export`` writes beside its model file.
EXPORT_KIND = "laptnet-export"


def export_sidecar(path) -> Path:
    """The sidecar of an exported model file: ``FILE.json`` beside it (``model.onnx`` -> ``model.onnx.json``)."""
    path = Path(path)
    return path.with_name(path.name + ".json")


def _file_sha256(path: Path) -> str | None:
    import hashlib

    digest = hashlib.sha256()
    try:
        with open(path, "rb") as f:
            for block in iter(lambda: f.read(1 << 20), b""):
                digest.update(block)
    except OSError:
        return None
    return digest.hexdigest()


def check_export_files(path, option: str, inputs=()) -> tuple[Path, Path]:
    """(model file, sidecar) that ``laptnet export`` may write: each new, or the export's own. A sidecar is
    laptnet's when it is JSON of format ``laptnet-export``; a model file when the sidecar beside it names
    it with its sha256 (laptnet replaces only its own files; nothing is written before this check)."""
    target = check_output_path(path, option, folder=False)
    sidecar = export_sidecar(target)
    check_not_input(target, option, inputs)
    check_not_input(sidecar, option, inputs)
    if sidecar.is_dir():
        raise LaptnetError(f"{option} {path}: its sidecar {sidecar} is a folder (nothing was written)")
    record = _read_json(sidecar) if sidecar.exists() else None
    ours = isinstance(record, dict) and record.get("format") == EXPORT_KIND
    if sidecar.exists() and not ours:
        raise LaptnetError(f"{option} {path}: {sidecar} exists and is not a laptnet export sidecar (laptnet replaces "
                           f"only its own); choose another {option} (nothing was written)")
    if target.exists() and not (ours and record.get("file") == target.name
                                and record.get("sha256") == _file_sha256(target)):
        raise LaptnetError(f"{option} {path}: exists and is not a file laptnet export wrote (no sidecar "
                           f"{sidecar.name} naming it); choose another {option} (nothing was written)")
    return target.absolute(), sidecar.absolute()
