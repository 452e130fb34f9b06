"""``--on-error skip``: one bad file in 34,000 need not stop a run, but it must be on record.

precompute-depth leaves out a sample whose LiDAR file is missing or corrupt (manifest
``skipped``); train replaces a training sample whose images fail to load by the next sample of
the epoch order (RUN/skipped.jsonl), exactly again on resume; eval leaves such a sample out of
every row (report ``skipped``). Without the option each of these stops, and a run without errors
writes exactly what it wrote before (tests/test_output_identity.py pins those bytes).
"""

from __future__ import annotations

import json

import pytest
import torch
from faultkit import GRID, TINY, VERSION, assert_refused, copy_dataroot, replace_bytes, run_cli, truncate


@pytest.fixture(scope="module")
def bad_lidar(synth_root, facts, tmp_path_factory):
    """A copy of the dataset with the LiDAR file of two training samples missing and truncated."""
    root = copy_dataroot(synth_root, tmp_path_factory.mktemp("bad-lidar") / "data")
    (root / facts.files[(facts.train[0], "LIDAR_TOP")]).unlink()
    truncate(root / facts.files[(facts.train[1], "LIDAR_TOP")], 1234)
    return root


def _depth_argv(root, out, *extra):
    return ["precompute-depth", "--dataroot", root, "--version", VERSION, "--out", out, "--final-dim", "64", "176",
            "--downsample", "16", "--downsample", "8", "--workers", "1", *extra]


@pytest.fixture(scope="module")
def skipped_depth(bad_lidar, tmp_path_factory):
    from laptnet_cli.cli import main

    base = tmp_path_factory.mktemp("skipped-depth")
    main([str(a) for a in _depth_argv(bad_lidar, base / "depth", "--on-error", "skip", "--shard-size", "4")])
    main(["gen-gt", "--dataroot", str(bad_lidar), "--version", VERSION, "--out", str(base / "gt"), *GRID,
          "--workers", "1"])
    return base


def test_depth_skips_bad_lidar_files_and_says_so(bad_lidar, facts, tmp_path, capsys):
    out = tmp_path / "depth"
    outcome = run_cli(_depth_argv(bad_lidar, out, "--on-error", "skip", "--shard-size", "4", "--workers", "2"), capsys)
    assert outcome.code == 0, outcome.err
    said = " ".join(outcome.err.split())
    assert "skipped 2 sample(s) after data errors (--on-error skip; listed in manifest.json under 'skipped')" in said
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["rows"] == 10 * 6
    assert [e["sample_token"] for e in manifest["skipped"]] == facts.train[:2]
    assert "LiDAR file missing" in manifest["skipped"][0]["reason"]
    assert "truncated or not a .pcd.bin" in manifest["skipped"][1]["reason"]
    # a run that may not skip redoes those shards, and stops at the bad file
    outcome = run_cli(_depth_argv(bad_lidar, out, "--shard-size", "4"), capsys)
    assert_refused(outcome, r"LIDAR_TOP/\S+\.pcd\.bin: LiDAR file missing", [out / "manifest.json"])


def test_training_needs_skip_to_go_on_without_samples_depth_skipped(bad_lidar, skipped_depth, facts, tmp_path, capsys):
    argv = ["train", "--dataroot", bad_lidar, "--version", VERSION, "--gt", skipped_depth / "gt", "--depth",
            skipped_depth / "depth", "--out", tmp_path / "run", *TINY, "--steps", "1", "--val-split", "", "--workers",
            "0"]
    assert_refused(run_cli(argv, capsys), r"depth/manifest\.json: no depth maps for 2 of the 8 training samples "
                                          r"\(split 'train'\): precompute-depth skipped them \(e\.g\. \w+: .*LiDAR "
                                          r"file missing\); pass --on-error skip", [tmp_path / "run" / "last.pt"])
    outcome = run_cli([*argv, "--on-error", "skip"], capsys)
    assert outcome.code == 0, outcome.err
    lines = [json.loads(line) for line in (tmp_path / "run" / "skipped.jsonl").read_text().splitlines()]
    assert [(e["step"], e["split"], e["sample_token"]) for e in lines] == [(0, "train", t) for t in facts.train[:2]]
    assert json.loads((tmp_path / "run" / "config.json").read_text())["train_samples"] == 6


@pytest.fixture(scope="module")
def bad_images(synth_root, facts, tmp_path_factory):
    """CAM_FRONT of the first train and the first val sample: truncated, and not a JPEG at all."""
    root = copy_dataroot(synth_root, tmp_path_factory.mktemp("bad-images") / "data")
    truncate(root / facts.files[(facts.train[0], "CAM_FRONT")], 0.5)
    replace_bytes(root / facts.files[(facts.val[0], "CAM_FRONT")], b"not an image")
    return root


def _train_argv(root, train_inputs, out, *extra):
    return ["train", "--dataroot", root, "--version", VERSION, "--gt", train_inputs["gt"], "--depth",
            train_inputs["depth"], "--out", out, *TINY, "--batch-size", "4", "--val-every", "2", "--precision",
            "fp32", "--seed", "1", *extra]


def test_training_replaces_unreadable_samples_and_resumes_exactly(bad_images, train_inputs, facts, tmp_path, capsys):
    whole, parts = tmp_path / "whole", tmp_path / "parts"
    assert_refused(run_cli(_train_argv(bad_images, train_inputs, whole, "--steps", "4", "--workers", "0"), capsys),
                   r"CAM_FRONT/\S+\.jpg: truncated JPEG", [whole / "last.pt"])
    outcome = run_cli(_train_argv(bad_images, train_inputs, whole, "--steps", "4", "--workers", "0", "--on-error",
                                  "skip", "--overwrite"), capsys)
    assert outcome.code == 0, outcome.err
    assert "skipped 4 sample load(s), 2 distinct sample(s), after data errors" in " ".join(outcome.err.split())
    lines = [json.loads(line) for line in (whole / "skipped.jsonl").read_text().splitlines()]
    # the bad train sample once per epoch (8 samples, 2 steps of 4), the bad val sample at each validation
    assert sorted((e["split"], e["sample_token"]) for e in lines) == sorted(
        [("train", facts.train[0])] * 2 + [("val", facts.val[0])] * 2)
    metrics = [json.loads(line) for line in (whole / "metrics.jsonl").read_text().splitlines()]
    assert [m["val_samples"] for m in metrics] == [3, 3] and sum(m["skipped"] for m in metrics) == 4
    # stopped after step 2 and resumed (with loader workers): the same replacements, the same weights
    assert run_cli(_train_argv(bad_images, train_inputs, parts, "--steps", "2", "--workers", "0", "--on-error",
                               "skip"), capsys).code == 0
    assert run_cli(_train_argv(bad_images, train_inputs, parts, "--steps", "4", "--workers", "2", "--resume"),
                   capsys).code == 0
    a = torch.load(whole / "last.pt", weights_only=True)["state_dict"]
    b = torch.load(parts / "last.pt", weights_only=True)["state_dict"]
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert (parts / "skipped.jsonl").read_text() == (whole / "skipped.jsonl").read_text()


def test_eval_leaves_unreadable_samples_out_of_every_row(bad_images, train_inputs, trained_run, facts, tmp_path,
                                                         capsys):
    argv = ["eval", "--checkpoint", trained_run / "best.pt", "--dataroot", bad_images, "--version", VERSION, "--gt",
            train_inputs["gt"], "--depth", train_inputs["depth"], "--report", tmp_path / "report.json",
            "--save-predictions", tmp_path / "pred", "--workers", "0", "--condition", "all"]
    assert_refused(run_cli(argv, capsys), r"CAM_FRONT/\S+\.jpg: not a readable image",
                   [tmp_path / "report.json", tmp_path / "pred" / "manifest.json"])
    outcome = run_cli([*argv, "--on-error", "skip", "--workers", "2"], capsys)
    assert outcome.code == 0, outcome.err
    report = json.loads((tmp_path / "report.json").read_text())
    assert [e["sample_token"] for e in report["skipped"]] == [facts.val[0]]
    assert report["rows"][0]["samples"] == 3
    pred = json.loads((tmp_path / "pred" / "manifest.json").read_text())
    assert pred["rows"] == 3 and [e["sample_token"] for e in pred["skipped"]] == [facts.val[0]]


def test_runs_without_errors_write_no_skip_records(train_inputs, trained_run):
    """The session's outputs were made by runs that met no error: no trace of the option in them."""
    for folder in (train_inputs["gt"], train_inputs["depth"]):
        assert "skipped" not in json.loads((folder / "manifest.json").read_text())
    assert not (trained_run / "skipped.jsonl").exists()
    assert all("skipped" not in json.loads(line) for line in (trained_run / "metrics.jsonl").read_text().splitlines())
