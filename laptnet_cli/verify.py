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

from laptnet_cli.errors import LaptnetError

SHARDED = ("laptnet-gt", "laptnet-pred", "laptnet-depth", "laptnet-coverage")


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
    if (out / ".laptnet" / "header.json").exists() and not (out / "config.json").exists():
        return _unfinished_sharded(out), ""
    if any((out / name).exists() for name in ("config.json", "last.pt", "metrics.jsonl")):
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
    from laptnet_cli.shards import read_manifest, sha256_file, unlisted_shards

    where = out / "manifest.json"
    try:
        fmt = json.loads(where.read_bytes()).get("format")
    except (ValueError, AttributeError, OSError):
        fmt = None
    if fmt not in SHARDED:
        try:
            read_manifest(out, "laptnet-gt")
        except LaptnetError as exc:
            return [str(exc) if fmt is None else f"{where}: unknown format '{fmt}'"], ""
    try:
        manifest = read_manifest(out, fmt)
        reader = _shard_reader(out, manifest, fmt)
    except LaptnetError as exc:
        return [str(exc)], ""
    problems, tokens = [], []
    for k, shard in enumerate(manifest["shards"]):
        path = out / shard["file"]
        if not path.is_file():
            problems.append(f"{path}: shard listed in the manifest is missing")
            continue
        if sha256_file(path) != shard["sha256"]:
            problems.append(f"{path}: checksum does not match the manifest (corrupt or changed shard)")
            continue
        try:
            shard_tokens = reader(k, path)
        except LaptnetError as exc:
            problems.append(str(exc))
            continue
        if len(shard_tokens) != shard["rows"] // (len(manifest["cameras"]) if fmt == "laptnet-depth" else 1):
            problems.append(f"{path}: holds {len(shard_tokens)} samples, the manifest says {shard['rows']} rows")
        tokens += shard_tokens
    for path in unlisted_shards(out, manifest):
        problems.append(f"{path}: shard file not listed in {where} (a glob over the folder would read it as rows); "
                        "remove it, or write the folder again")
    if len(set(tokens)) != len(tokens):
        problems.append(f"{where}: some samples appear in more than one row")
    skipped = manifest.get("skipped") or []
    note = f"; {len(skipped)} sample(s) skipped by --on-error skip (manifest 'skipped')" if skipped else ""
    summary = (f"{out}: {fmt}, {manifest['rows']} rows in {len(manifest['shards'])} shard(s), checksums and row "
               f"counts match{note}")
    return problems, summary


def _shard_reader(out: Path, manifest: dict, fmt: str):
    """A function ``(k, path) -> sample tokens`` reading and decoding shard k of the folder whole
    (LaptnetError for a shard that does not decode), after checking the manifest's own keys."""
    from laptnet_cli.shards import fixed_binary_values, read_parquet_columns

    if fmt in ("laptnet-gt", "laptnet-pred"):
        from laptnet_cli.gt.format import GroundTruth, read_shard

        gt = GroundTruth(out, manifest)
        return lambda k, path: read_shard(path, gt.classes, gt.nbytes)["meta"]["sample_token"]
    if fmt == "laptnet-depth":
        from laptnet_cli.depth.format import DepthMaps

        depth = DepthMaps.open(out, verify=False)
        return lambda k, path: [s.sample_token for s in depth._read_shard(k)]
    from laptnet_cli.conventions import GridConfig

    where = out / "manifest.json"
    grid = GridConfig.from_dict(manifest.get("grid"), str(where))
    factors = manifest.get("downsample")
    if not isinstance(factors, list) or not factors or not all(isinstance(d, int) for d in factors):
        raise LaptnetError(f"{where}: key 'downsample' must be a list of factors, got {factors!r}")

    def coverage_shard(k, path):
        table = read_parquet_columns(path, ["sample_token"] + [f"count_{d}" for d in factors])
        for d in factors:
            fixed_binary_values(table.column(f"count_{d}"), 2 * grid.H * grid.W, path, f"count_{d}")
        return table.column("sample_token").to_pylist()

    return coverage_shard


def _unfinished_sharded(out: Path) -> list:
    records = sorted((out / ".laptnet").glob("part-*.json"))
    shards = sorted(out.glob("part-*"))
    return [f"{out / 'manifest.json'}: missing; the folder is unfinished ({len(records)} shard(s) recorded done, "
            f"{len(shards)} shard file(s)); run the same command again to finish it"]


# --- training runs ----------------------------------------------------------------------------
def _read_jsonl(path: Path, problems: list) -> list:
    lines = []
    for n, text in enumerate(path.read_text(errors="replace").splitlines(), start=1):
        if not text.strip():
            continue
        try:
            line = json.loads(text)
        except ValueError:
            problems.append(f"{path}: line {n} is not JSON (cut off by a kill? --resume drops it)")
            continue
        if not isinstance(line, dict) or not isinstance(line.get("step"), int):
            problems.append(f"{path}: line {n} has no integer 'step'")
            continue
        lines.append(line)
    return lines


def _checkpoint(path: Path, problems: list):
    from laptnet_cli.train.checkpoint import load_checkpoint

    try:
        return load_checkpoint(path)
    except LaptnetError as exc:
        problems.append(str(exc))
        return None


def _verify_run(run: Path) -> tuple[list, str]:
    problems = []
    config_path = run / "config.json"
    info = None
    if not config_path.exists():
        problems.append(f"{config_path}: missing; not a complete training run folder")
    else:
        try:
            info = json.loads(config_path.read_text())
            if not isinstance(info, dict) or not isinstance(info.get("config"), dict):
                raise ValueError("no 'config' object")
        except (ValueError, OSError) as exc:
            problems.append(f"{config_path}: malformed ({exc})")
            info = None
    metrics_path = run / "metrics.jsonl"
    metrics = _read_jsonl(metrics_path, problems) if metrics_path.exists() else []
    steps = [m["step"] for m in metrics]
    if steps != sorted(set(steps)):
        problems.append(f"{metrics_path}: steps are not increasing ({steps})")
    ckpts = {}
    for name in ("last.pt", "best.pt"):
        path = run / name
        if not path.exists():
            problems.append(f"{path}: missing (no checkpoint written yet: the run stopped before its first)")
        else:
            ckpts[name] = _checkpoint(path, problems)
    last, best = ckpts.get("last.pt"), ckpts.get("best.pt")
    for name, ckpt in ckpts.items():
        if ckpt is not None and info is not None:
            problems += _against_config(run / name, ckpt, info)
    if last is not None and best is not None:
        for key in ("classes", "grid", "preprocessing", "downsample", "model_config"):
            if last.get(key) != best.get(key):
                problems.append(f"{run / 'best.pt'}: '{key}' differs from last.pt's ({best.get(key)} vs "
                                f"{last.get(key)})")
        if int(best["step"]) > int(last["step"]):
            problems.append(f"{run / 'best.pt'}: at step {best['step']}, after last.pt's {last['step']}")
    total = info.get("total_steps") if info else None
    if last is not None:
        step = int(last["step"])
        if metrics_path.exists() and steps and steps[-1] != step:
            problems.append(f"{metrics_path}: ends at step {steps[-1]} but last.pt is at step {step} (killed "
                            "between the two? --resume puts them back in step)")
        elif not steps:
            problems.append(f"{metrics_path}: no line for last.pt's step {step}")
        if isinstance(total, int) and step < total:
            problems.append(f"{run / 'last.pt'}: at step {step} of {total}: the run is unfinished (--resume to go on)")
    skipped_path = run / "skipped.jsonl"
    skipped = _read_jsonl(skipped_path, problems) if skipped_path.exists() else []
    summary = f"{run}: training run"
    if last is not None:
        summary += f" of {last.get('model')} at step {last['step']}" + (f" of {total}" if total else "")
        if best is not None:
            mean = (best.get("best") or {}).get("mean_iou")
            summary += f", best.pt at step {best['step']}" + (f" (mean IoU {mean:.4f})" if mean is not None else "")
    summary += f", {len(metrics)} metrics line(s)"
    if skipped:
        summary += f", {len(skipped)} skipped sample load(s) in skipped.jsonl"
    return problems, summary + "; checkpoints load and agree with config.json"


def _against_config(path: Path, ckpt: dict, info: dict) -> list:
    """A checkpoint against its run's config.json: classes, model and grid."""
    problems = []
    cfg, model_cfg = info.get("config") or {}, info.get("model_config") or {}
    if "classes" in cfg and list(ckpt["classes"]) != list(cfg["classes"]):
        problems.append(f"{path}: classes {ckpt['classes']} differ from config.json's {cfg['classes']}")
    if model_cfg and ckpt.get("model_config") != model_cfg:
        problems.append(f"{path}: model_config differs from config.json's")
    grid = ckpt.get("grid") or {}
    for key in ("xbound", "ybound", "zbound"):
        if key in model_cfg and [float(v) for v in grid.get(key, [])] != [float(v) for v in model_cfg[key]]:
            problems.append(f"{path}: grid {key} {grid.get(key)} differs from config.json's {model_cfg[key]}")
    return problems


def _verify_checkpoint_file(path: Path) -> tuple[list, str]:
    problems = []
    ckpt = _checkpoint(path, problems)
    if ckpt is None:
        return problems, ""
    grid = ckpt["grid"]
    return problems, (f"{path}: checkpoint of {ckpt.get('model')} at step {ckpt['step']}, classes "
                      f"{', '.join(ckpt['classes'])}, grid x {grid.get('xbound')} y {grid.get('ybound')}")
