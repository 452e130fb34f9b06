"""A newcomer's first day: train --resume reads the data options from the run's config.json (given ones must
be the run's); close matches for typos (a class, an option, a condition); the grid-mismatch error gives
the gen-gt command that makes GT of the checkpoint's grid, and that command works."""

from __future__ import annotations

import json
import shlex
import shutil

import pytest

from laptnet_cli.cli import main
from stage_args import refused

VERSION = "v1.0-synth"


def test_resume_reads_the_data_options_from_the_run(train_inputs, trained_run, tmp_path, capsys):
    run = tmp_path / "run"
    shutil.copytree(trained_run, run)
    info = json.loads((run / "config.json").read_text())
    # none given: the run's (a respelled dataroot given is the same folder)
    capsys.readouterr()
    main(["train", "--out", str(run), "--resume", "--steps", "21", "--workers", "0",
          "--dataroot", str(train_inputs["root"]) + "/"])
    from laptnet_cli.checkpoint import load_checkpoint

    assert load_checkpoint(run / "last.pt")["step"] == 21
    assert json.loads((run / "config.json").read_text())["gt"] == info["gt"]
    # a given one wins (the GT moved to another folder: here a copy), checked against the checkpoint as ever
    moved_gt = tmp_path / "gt-moved"
    shutil.copytree(train_inputs["gt"], moved_gt)
    main(["train", "--out", str(run), "--resume", "--gt", str(moved_gt), "--steps", "22", "--workers", "0"])
    assert load_checkpoint(run / "last.pt")["step"] == 22


def test_train_without_data_options_says_what_is_needed(tmp_path, capsys):
    err = refused(["train", "--out", str(tmp_path / "r")], capsys)
    assert "--dataroot and --gt: needed to train" in err
    err = refused(["train", "--out", str(tmp_path / "r"), "--resume"], capsys)
    assert "--dataroot and --gt: needed to train (--resume reads them from RUN/config.json" in err
    assert not (tmp_path / "r").exists()


def test_close_matches_for_typos(train_inputs, tmp_path, capsys):
    err = refused(["gen-gt", "--dataroot", str(train_inputs["root"]), "--version", VERSION, "--out",
                    str(tmp_path / "g"), "--classes", "vehical"], capsys)
    assert "--classes: unknown class or map layer 'vehical'; did you mean 'vehicle'?" in err
    capsys.readouterr()
    with pytest.raises(SystemExit) as exc:  # a bad option: click's usage message, not one error line
        main(["train", "--batchsize", "3"])
    err = capsys.readouterr().err
    assert exc.value.code == 2, err
    assert "--batchsize" in err and "--batch-size" in err  # click's own suggestion
    from laptnet_cli.errors import did_you_mean

    assert did_you_mean("walkwya", ["walkway", "vehicle"]) == "; did you mean 'walkway'?"
    assert did_you_mean("bevfusion", ["walkway", "vehicle"]) == ""


def test_a_misspelt_condition_is_an_error_a_new_word_a_warning(train_inputs, trained_run, tmp_path, capsys):
    common = ["eval", "--checkpoint", str(trained_run / "best.pt"), "--dataroot", str(train_inputs["root"]),
              "--version", VERSION, "--gt", str(train_inputs["gt"]), "--depth", str(train_inputs["depth"]),
              "--workers", "0"]
    err = refused([*common, "--condition", "nigth", "--report", str(tmp_path / "r.json")], capsys)
    assert "--condition nigth: matches no scene of split 'val'; did you mean 'night'?" in err
    assert not (tmp_path / "r.json").exists()
    capsys.readouterr()
    main([*common, "--condition", "fog", "--condition", "night", "--report", str(tmp_path / "r.json")])
    assert "warning: --condition fog matches no scene" in capsys.readouterr().err
    rows = {r["condition"]: r for r in json.loads((tmp_path / "r.json").read_text())["rows"]}
    assert rows["fog"]["samples"] == 0 and rows["night"]["samples"] > 0
    err = refused(["viz", "--dataroot", str(train_inputs["root"]), "--version", VERSION, "--gt",
                    str(train_inputs["gt"]), "--split", "val", "--condition", "nigth", "--out",
                    str(tmp_path / "pictures")], capsys)
    assert "matches split 'val' and condition 'nigth'; did you mean 'night'?" in err
    from laptnet_cli.conditions import misspelt_builtin

    assert misspelt_builtin("nigth") == "; did you mean 'night'?" and misspelt_builtin("rian") != ""
    assert misspelt_builtin("night") == "" and misspelt_builtin("fog") == "" and misspelt_builtin("snow") == ""


def test_grid_mismatch_says_how_to_make_gt_of_the_checkpoints_grid(train_inputs, trained_run, tmp_path, capsys):
    coarse = tmp_path / "gt2"
    main(["gen-gt", "--dataroot", str(train_inputs["root"]), "--version", VERSION, "--out", str(coarse),
          "--xbound", "-32", "32", "2", "--ybound", "-32", "32", "2", "--workers", "1"])
    common = ["eval", "--checkpoint", str(trained_run / "best.pt"), "--dataroot", str(train_inputs["root"]),
              "--version", VERSION, "--depth", str(train_inputs["depth"]), "--workers", "0"]
    err = refused([*common, "--gt", str(coarse)], capsys)
    assert "grid xbound [-32.0, 32.0, 1.0] differs from" in err
    command = err.split("make GT of the checkpoint's grid with: ", 1)[1].strip()
    words = shlex.split(command)
    assert words[:2] == ["laptnet", "gen-gt"] and "--xbound" in words and words[words.index("--xbound") + 1:][:3] == \
        ["-32", "32", "1"]
    main(words[1:] + ["--workers", "1"])  # the command as printed makes GT the checkpoint evaluates on
    fixed = words[words.index("--out") + 1]
    main([*common, "--gt", fixed])
