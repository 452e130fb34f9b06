"""What training says and keeps along the way (issue 23): --log-every lines, the last line naming the
checkpoints, --save-every step checkpoints, ``eval --checkpoint RUN/``, and the panels of ``train --help``."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest
import torch

from laptnet_cli.cli import main
from laptnet_cli.errors import LaptnetError
from laptnet_cli.run_folder import RunFolder
from laptnet_cli.train.config import TrainConfig
from stage_args import stage_args

TINY = ["--encoder", "resnet18", "--encoder-width", "8", "--channels", "16", "--decoder-width", "8", "--batch-size",
        "2", "--lr", "3e-3", "--workers", "0", "--precision", "fp32", "--val-every", "3"]


def _train(inputs, out, *extra):
    main(stage_args("train", inputs, "--out", str(out), *TINY, *extra))


def _lines(run) -> list:
    """metrics.jsonl without its timings."""
    lines = [json.loads(text) for text in (Path(run) / "metrics.jsonl").read_text().splitlines()]
    for line in lines:
        line.pop("samples_per_second")
    return lines


def _tensors(path) -> dict:
    ckpt = torch.load(path, map_location="cpu", weights_only=True)
    return {k: v for k, v in ckpt["state_dict"].items()}


@pytest.fixture(scope="module")
def logged_run(train_inputs, tmp_path_factory):
    """6 steps, validation every 3, a loss line every 2, step checkpoints every 3; and what it printed."""
    import contextlib
    import io

    run = tmp_path_factory.mktemp("logs") / "run"
    err = io.StringIO()
    with contextlib.redirect_stderr(err):  # not a terminal: a scheduler's log
        _train(train_inputs, run, "--steps", "6", "--log-every", "2", "--save-every", "3")
    return run, err.getvalue()


def test_log_lines_go_to_the_log_and_to_metrics_jsonl_between_checkpoints(logged_run):
    run, err = logged_run
    printed = re.findall(r"^step (\d+)/6  loss \d+\.\d{4}  \d+\.\d\d samples/s  ETA \d+:\d\d:\d\d$", err, re.M)
    assert printed == ["2", "4"]  # step 6 is a checkpoint step: its own line (with the IoU) is printed instead
    lines = _lines(run)
    assert [(line["step"], "iou" in line) for line in lines] == [(2, False), (3, True), (4, False), (6, True)]
    assert set(lines[0]) == {"step", "epoch", "loss"}
    assert RunFolder(run).problems() == []


def test_the_last_line_names_best_pt_and_last_pt(logged_run, train_inputs, tmp_path, capsys):
    run, err = logged_run
    last = err.strip().splitlines()[-1]
    best = torch.load(run / "best.pt", weights_only=True)
    assert last == (f"best.pt at step {best['step']} (mean IoU {best['best']['mean_iou']:.3f}) in {run}; last.pt at "
                    "step 6")
    _train(train_inputs, tmp_path / "noval", "--steps", "2", "--val-split", "")
    assert capsys.readouterr().err.strip().splitlines()[-1] == (f"no validation split: last.pt at step 2 in "
                                                                f"{tmp_path / 'noval'}")


def test_log_lines_change_nothing_else_and_resume_writes_them_again(logged_run, train_inputs, tmp_path):
    """The checkpoint lines and weights of a run without log lines are those of the logged run (so the
    default --log-every 50 leaves a short run, e.g. test_output_identity's 6 steps, as it was); a
    resumed run ends with the logged run's metrics.jsonl, a line left after its checkpoint dropped."""
    run, _ = logged_run
    quiet = tmp_path / "quiet"
    _train(train_inputs, quiet, "--steps", "6", "--log-every", "0", "--save-every", "3")
    assert _lines(quiet) == [line for line in _lines(run) if "iou" in line]
    parts = tmp_path / "parts"
    _train(train_inputs, parts, "--steps", "3", "--log-every", "2", "--save-every", "3")
    with open(parts / "metrics.jsonl", "a") as f:  # as a run killed after its step-4 log line leaves it
        f.write(json.dumps({"step": 4, "epoch": 1.0, "loss": 9.0, "samples_per_second": 1.0}) + "\n")
    _train(train_inputs, parts, "--resume", "--steps", "6", "--log-every", "2")
    assert _lines(parts) == _lines(run)
    a, b = _tensors(run / "last.pt"), _tensors(parts / "last.pt")
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_save_every_keeps_step_checkpoints_that_verify_accepts(logged_run, capsys):
    run, _ = logged_run
    folder = RunFolder(run)
    assert [(step, path.name) for step, path in folder.step_checkpoints()] == [(3, "step-000003.pt"),
                                                                               (6, "step-000006.pt")]
    assert torch.load(folder.step_checkpoint(3), weights_only=True)["step"] == 3
    problems, summary = folder.report()
    assert problems == [] and "2 step checkpoint(s)" in summary
    main(["verify", str(folder.step_checkpoint(3))])
    assert "checkpoint of laptnet at step 3" in capsys.readouterr().out


def test_eval_takes_a_run_folder_for_its_best_pt(logged_run, train_inputs, tmp_path, capsys):
    run, _ = logged_run
    report = tmp_path / "report.json"
    main(stage_args("eval", train_inputs, "--checkpoint", str(run), "--report", str(report), "--workers", "0"))
    assert f"--checkpoint {run}: a run folder; using {run / 'best.pt'}" in capsys.readouterr().err
    assert str(run / "best.pt") in report.read_text()
    from laptnet_cli.eval.inputs import checkpoint_file

    with pytest.raises(LaptnetError, match="is a folder, not a checkpoint file or a training run folder"):
        checkpoint_file(tmp_path)


def test_metrics_picture_draws_log_lines_and_the_iou_of_validation_lines_only(logged_run):
    from laptnet_cli.pictures import metrics_picture

    run, _ = logged_run
    lines = RunFolder(run).metrics_lines()
    lines.append({"step": 8, "epoch": 2.0, "loss": 0.5, "samples_per_second": 1.0})  # a log line last: unfinished
    assert metrics_picture(lines).shape == (360, 900, 3)
    assert metrics_picture([lines[0]]).shape == (360, 900, 3)  # a run's first line: loss only


def test_log_every_and_save_every_are_checked_and_resumable():
    from laptnet_cli.train.config import RESUMABLE_CHANGES

    assert {"log_every", "save_every"} <= RESUMABLE_CHANGES
    for name in ("log_every", "save_every"):
        with pytest.raises(LaptnetError, match=f"--{name.replace('_', '-')}: must be a whole number >= 0"):
            TrainConfig(**{name: -1})


def test_train_help_groups_its_options_in_panels():
    from typer.testing import CliRunner

    from laptnet_cli.cli import app

    text = CliRunner().invoke(app, ["train", "--help"], env={"COLUMNS": "120"}).output
    titles = re.findall(r"╭─ (\w+) ─", text)
    assert titles == ["Options", "Data", "Model", "Optimisation", "Schedule", "Hardware", "Run"]
    schedule = text[text.index("╭─ Schedule"):text.index("╭─ Hardware")]
    assert all(option in schedule for option in ("--steps", "--val-every", "--log-every", "--save-every"))
