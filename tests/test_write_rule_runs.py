"""Spec §8's one exception to "no output inside an input": eval's report and CSV and viz's pictures may go
inside the run folder of a checkpoint they read (RUN/eval.json, RUN/viz/), as LSS and mmdet3d users keep
them, but never onto a name of the run's own layout (RunFolder.own_name), and every other output inside
an input (predictions in the run, a report in the GT, a report beside a loose checkpoint that is no run
folder) stays refused, before a file is touched."""

from __future__ import annotations

import hashlib
import json
import os
import shutil

import pytest

from laptnet_cli.cli import main
from stage_args import refused

VERSION = "v1.0-synth"


def _snapshot(root) -> dict:
    seen = {}
    for dirpath, dirnames, filenames in os.walk(root):
        seen.update({os.path.join(dirpath, d): "dir" for d in dirnames})
        for name in filenames:
            with open(os.path.join(dirpath, name), "rb") as f:
                seen[os.path.join(dirpath, name)] = hashlib.sha256(f.read()).hexdigest()
    return seen


@pytest.fixture()
def run(trained_run, tmp_path):
    copy = tmp_path / "run"
    shutil.copytree(trained_run, copy)
    return copy


def _eval(train_inputs, checkpoint, *extra):
    return ["eval", "--checkpoint", str(checkpoint), "--dataroot", str(train_inputs["root"]), "--version", VERSION,
            "--gt", str(train_inputs["gt"]), "--depth", str(train_inputs["depth"]), "--workers", "0", *extra]


def test_own_names_of_a_run_folder():
    from laptnet_cli.run_folder import RunFolder

    for name in ("config.json", "metrics.jsonl", "last.pt", "best.pt", "skipped.jsonl", "metrics.png",
                 "distributed.json", ".laptnet", "step-000500.pt", "step-1234567.pt", ".last.pt.tmp-123"):
        assert RunFolder.own_name(name), name
    for name in ("eval.json", "eval.csv", "viz", "report.json", "step-5.pt", "best.pt.bak", "pictures"):
        assert not RunFolder.own_name(name), name


def test_eval_report_and_csv_inside_the_checkpoints_run(train_inputs, run):
    main(_eval(train_inputs, run / "best.pt", "--report", str(run / "eval.json"), "--csv", str(run / "eval.csv"),
               "--split", "val"))
    report = json.loads((run / "eval.json").read_text())
    assert report["format"] == "laptnet-eval" and report["rows"]
    assert (run / "eval.csv").read_text().startswith("checkpoint,model,condition")
    main(_eval(train_inputs, run / "best.pt", "--report", str(run / "reports" / "val.json")))  # a sub-folder too
    assert (run / "reports" / "val.json").is_file()
    from laptnet_cli.run_folder import RunFolder

    assert RunFolder(run).problems() == []  # the run is still whole (verify)


def test_viz_pictures_inside_the_checkpoints_run(train_inputs, run):
    main(["viz", "--dataroot", str(train_inputs["root"]), "--version", VERSION, "--gt", str(train_inputs["gt"]),
          "--depth", str(train_inputs["depth"]), "--checkpoint", str(run / "best.pt"), "--split", "val", "--limit",
          "1", "--out", str(run / "viz")])
    assert len(list((run / "viz").glob("*.png"))) == 1


def test_names_of_the_runs_layout_and_other_inputs_stayrefused(train_inputs, run, tmp_path, capsys):
    before = _snapshot(tmp_path)
    for option, target in (("--report", run / "best.pt"), ("--report", run / "metrics.jsonl"),
                           ("--csv", run / "config.json"), ("--csv", run / "metrics.png"),
                           ("--report", run / "step-000040.pt"), ("--report", run / ".laptnet" / "r.json")):
        err = refused(_eval(train_inputs, run / "best.pt", option, str(target)), capsys)
        assert str(target) in err and "own layout" in err and "nothing was written" in err
    assert str(run) in refused(_eval(train_inputs, run / "best.pt", "--report", str(run)), capsys)
    err = refused(_eval(train_inputs, run / "best.pt", "--report", str(run / "config.json")), capsys)
    assert "config.json is a name of the run folder's own layout" in err
    # predictions are no report: inside the run they stay refused
    err = refused(_eval(train_inputs, run / "best.pt", "--save-predictions", str(run / "pred")), capsys)
    assert "lies inside the run folder of --checkpoint" in err
    # a loose checkpoint's folder is no run folder: nothing goes inside it
    loose = tmp_path / "models"
    loose.mkdir()
    shutil.copy(run / "best.pt", loose / "best.pt")
    before = _snapshot(tmp_path)
    err = refused(_eval(train_inputs, loose / "best.pt", "--report", str(loose / "eval.json")), capsys)
    assert "lies inside the run folder of --checkpoint" in err
    gt_before = _snapshot(train_inputs["gt"])
    err = refused(_eval(train_inputs, run / "best.pt", "--report", str(train_inputs["gt"] / "eval.json")), capsys)
    assert "lies inside --gt" in err
    viz = ["viz", "--dataroot", str(train_inputs["root"]), "--version", VERSION, "--gt", str(train_inputs["gt"]),
           "--checkpoint", str(run / "best.pt"), "--split", "val", "--limit", "1"]
    for target in (run / ".laptnet", run / "metrics.png", run):
        err = refused([*viz, "--out", str(target)], capsys)
        assert str(target) in err
    err = refused(["viz", "--run", str(run), "--out", str(run / "curves")], capsys)  # no checkpoint read
    assert "lies inside --run" in err
    assert _snapshot(tmp_path) == before and _snapshot(train_inputs["gt"]) == gt_before
