"""Which checkpoint a report row used and on what it was chosen: best.pt is chosen on the validation split
(the best mean IoU of the run's validations), which eval may then report; every row names its file, its
step and that rule, and eval says so when the split it reports is the one best.pt was chosen on."""

from __future__ import annotations

import json

from laptnet_cli.cli import main
from laptnet_cli.eval.format import checkpoint_choice


def _ckpt(step=300, best_step=200, val_split="val", val_every=100):
    return {"step": step, "best": {"step": best_step, "mean_iou": 0.25},
            "train_config": {"val_split": val_split, "val_every": val_every}}


def test_choice_by_file_and_checkpoint():
    best = checkpoint_choice("/r/best.pt", _ckpt(step=200))
    assert (best["file"], best["rule"], best["split"], best["metric"], best["value"]) == \
        ("best.pt", "best_val", "val", "mean_iou", 0.25)
    assert "best mean IoU on split 'val', validated every 100 steps, at step 200" in best["text"]
    last = checkpoint_choice("/r/last.pt", _ckpt())
    assert (last["rule"], last["split"], last["best_step"]) == ("last", None, 200)
    assert "latest step, 300; not chosen on validation (the best on split 'val'" in last["text"]
    kept = checkpoint_choice("/r/step-000100.pt", _ckpt(step=100, best_step=100))
    assert kept["rule"] == "kept_step" and "kept at step 100" in kept["text"]
    assert checkpoint_choice("/m/model.pt", _ckpt())["rule"] == "given"
    # a run without a validation split: best.pt is its first checkpoint, chosen on nothing
    assert checkpoint_choice("/r/best.pt", _ckpt(val_split="", best_step=None))["rule"] == "given"


def test_report_rows_say_which_checkpoint_and_how_chosen(train_inputs, trained_run, tmp_path, capsys):
    report = tmp_path / "r.json"
    capsys.readouterr()
    main(["eval", "--checkpoint", str(trained_run / "best.pt"), "--checkpoint", str(trained_run / "last.pt"),
          "--dataroot", str(train_inputs["root"]), "--version", "v1.0-synth", "--gt", str(train_inputs["gt"]),
          "--depth", str(train_inputs["depth"]), "--workers", "0", "--report", str(report)])
    err = capsys.readouterr().err
    rows = json.loads(report.read_text())["rows"]
    by_file = {r["checkpoint_file"]: r for r in rows}
    assert set(by_file) == {"best.pt", "last.pt"}
    assert by_file["best.pt"]["chosen"]["rule"] == "best_val" and by_file["best.pt"]["chosen"]["split"] == "val"
    assert by_file["last.pt"]["chosen"]["rule"] == "last"
    assert all(r["step"] == 20 for r in rows)  # trained_run: 20 steps, validated at 20
    assert "was chosen on split 'val', the split evaluated here" in err
    assert err.count("the split evaluated here") == 1  # best.pt only, not last.pt
    assert "best on val" in err and "last step" in err  # the table's chosen column
    main(["verify", str(report)])  # the new keys keep the report valid
