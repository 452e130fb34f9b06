"""``laptnet verify OUT``: ok (exit 0, one line) for whole folders of every kind; every problem of
a damaged one, one line each naming its file, and exit 1."""

from __future__ import annotations

import json

import pytest
import torch
from faultkit import VERSION, copy_folder, flip_byte, run_cli, truncate


def verify(out, capsys):
    outcome = run_cli(["verify", out], capsys)
    assert outcome.crashed is None and "Traceback" not in outcome.out + outcome.err
    return outcome


@pytest.fixture(scope="module")
def more_outputs(train_inputs, trained_run, tmp_path_factory):
    """A coverage folder and a predictions folder of the session's data."""
    from laptnet_cli.cli import main

    base = tmp_path_factory.mktemp("verify")
    data = ["--dataroot", str(train_inputs["root"]), "--version", VERSION]
    stages = ["--gt", str(train_inputs["gt"]), "--depth", str(train_inputs["depth"])]
    main(["coverage", *data, *stages, "--out", str(base / "coverage")])
    main(["eval", "--checkpoint", str(trained_run / "best.pt"), *data, *stages, "--save-predictions",
          str(base / "pred"), "--workers", "0"])
    return base


@pytest.mark.parametrize("kind, expect", [
    ("gt", r"laptnet-gt, 12 rows in 1 shard\(s\), checksums and row counts match"),
    ("depth", r"laptnet-depth, 72 rows in 1 shard\(s\)"),
    ("coverage", r"laptnet-coverage, 12 rows"),
    ("pred", r"laptnet-pred, 4 rows"),
    ("run", r"training run of laptnet at step 20 of 20, best\.pt at step 20 \(mean IoU"),
    ("checkpoint", r"checkpoint of laptnet at step 20, classes vehicle, human"),
])
def test_whole_outputs_are_ok(kind, expect, train_inputs, trained_run, more_outputs, capsys):
    import re

    out = {"gt": train_inputs["gt"], "depth": train_inputs["depth"], "run": trained_run,
           "checkpoint": trained_run / "last.pt"}.get(kind) or more_outputs / kind
    outcome = verify(out, capsys)
    assert outcome.code == 0, outcome.out
    (line,) = outcome.out.strip().splitlines()
    assert line.startswith(f"ok: {out}: ") and re.search(expect, line), line


def _problems(outcome) -> list:
    lines = outcome.out.strip().splitlines()
    assert outcome.code == 1 and lines[-1].endswith(f"{len(lines) - 1} problem(s) in " + lines[-1].split(" in ")[-1])
    return lines[:-1]


def test_every_damaged_shard_is_named(train_inputs, tmp_path, capsys):
    gt = copy_folder(train_inputs["gt"], tmp_path / "gt")
    depth = copy_folder(train_inputs["depth"], tmp_path / "depth")
    manifest = json.loads((gt / "manifest.json").read_text())
    manifest["shards"].append(dict(manifest["shards"][0], file="part-00001.parquet"))  # listed, never written
    manifest["rows"] *= 2
    (gt / "manifest.json").write_text(json.dumps(manifest))
    truncate(gt / "part-00000.parquet", 0.5)
    problems = _problems(verify(gt, capsys))
    assert problems == [f"{gt}/part-00000.parquet: checksum does not match the manifest (corrupt or changed shard)",
                        f"{gt}/part-00001.parquet: shard listed in the manifest is missing"]
    flip_byte(depth / "part-00000.parquet", 0.3)
    assert _problems(verify(depth, capsys)) == [
        f"{depth}/part-00000.parquet: checksum does not match the manifest (corrupt or changed shard)"]


def test_rows_that_disagree_with_the_manifest(train_inputs, tmp_path, capsys):
    """A shard replaced with another whose checksum was put in the manifest: the row count still tells."""
    from laptnet_cli.shards import sha256_file

    gt = copy_folder(train_inputs["gt"], tmp_path / "gt")
    manifest = json.loads((gt / "manifest.json").read_text())
    manifest["shards"][0]["rows"] = manifest["rows"] = 11
    manifest["shards"][0]["sha256"] = sha256_file(gt / "part-00000.parquet")
    (gt / "manifest.json").write_text(json.dumps(manifest))
    (problem,) = _problems(verify(gt, capsys))
    assert problem == f"{gt}/part-00000.parquet: holds 12 samples, the manifest says 11 rows"


def test_an_unfinished_folder(train_inputs, tmp_path, capsys):
    gt = copy_folder(train_inputs["gt"], tmp_path / "gt")
    (gt / "manifest.json").unlink()
    (problem,) = _problems(verify(gt, capsys))
    assert problem.startswith(f"{gt}/manifest.json: missing; the folder is unfinished (1 shard(s) recorded done")


def test_a_damaged_training_run(trained_run, tmp_path, capsys):
    run = copy_folder(trained_run, tmp_path / "run")
    truncate(run / "last.pt", 0.5)
    with open(run / "metrics.jsonl", "a") as f:
        f.write('{"step": 21, "lo')  # torn by a kill
    best = torch.load(run / "best.pt", weights_only=True)
    best["classes"] = ["vehicle"]
    torch.save(best, run / "best.pt")
    problems = _problems(verify(run, capsys))
    assert problems == [
        f"{run}/metrics.jsonl: line 2 is not JSON (cut off by a kill? --resume drops it)",
        problems[1],
        f"{run}/best.pt: classes ['vehicle'] differ from config.json's ['vehicle', 'human', 'movable_object', "
        "'drivable_area', 'walkway']",
    ]
    assert problems[1].startswith(f"{run}/last.pt: not a readable checkpoint (truncated or corrupt?)")


def test_an_unfinished_training_run(trained_run, tmp_path, capsys):
    run = copy_folder(trained_run, tmp_path / "run")
    info = json.loads((run / "config.json").read_text())
    info["total_steps"] = 40
    (run / "config.json").write_text(json.dumps(info))
    (problem,) = _problems(verify(run, capsys))
    assert problem == f"{run}/last.pt: at step 20 of 40: the run is unfinished (--resume to go on)"


def test_not_an_output_folder(synth_root, tmp_path, capsys):
    assert _problems(verify(synth_root, capsys)) == [
        f"{synth_root}: not a laptnet output folder (no manifest.json, no training run files, not a demo folder)"]
    assert _problems(verify(tmp_path / "nothing", capsys)) == [f"{tmp_path / 'nothing'}: no such file or folder"]
