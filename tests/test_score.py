"""laptnet score: eval's report from two folders in the GT format, without a model. On eval's own
predictions its rows equal eval's; a GT folder against itself scores 1.0; bad inputs are one-liners;
the docs' recipe for another tool's grids writes a folder it reads; no torch is imported."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from laptnet_cli.cli import main
from stage_args import refused, stage_args

VERSION = "v1.0-synth"
DOCS = Path(__file__).resolve().parents[1] / "docs" / "eval.md"
CONDITIONS = ["--condition", "all", "--condition", "night", "--condition", "rain"]
BANDS = ["--distance-bands", "0,10,20,100"]


def _score_args(inputs, pred, *extra):
    return ["score", "--gt", str(inputs["gt"]), "--pred", str(pred), "--dataroot", str(inputs["root"]),
            "--version", VERSION, *extra]


@pytest.fixture(scope="module")
def evaluated(train_inputs, trained_run, tmp_path_factory):
    """eval of the trained run on the val split under all/night/rain with bands, its predictions saved."""
    out = tmp_path_factory.mktemp("score-eval")
    main(stage_args("eval", train_inputs, "--checkpoint", str(trained_run / "best.pt"), *CONDITIONS, *BANDS,
                    "--report", str(out / "eval.json"), "--save-predictions", str(out / "pred"), "--workers", "0"))
    return {"report": json.loads((out / "eval.json").read_text()), "pred": out / "pred"}


def test_score_of_evals_predictions_equals_evals_report_row_for_row(train_inputs, evaluated, tmp_path):
    report, csv_path = tmp_path / "score.json", tmp_path / "score.csv"
    main(_score_args(train_inputs, evaluated["pred"], "--split", "val", *CONDITIONS, *BANDS, "--report", str(report),
                     "--csv", str(csv_path)))
    got, want = json.loads(report.read_text()), evaluated["report"]
    assert got["format"] == "laptnet-eval" and got["split"] == "val" and got["distance_bands"] == want["distance_bands"]
    assert len(got["rows"]) == len(want["rows"]) == 3
    for mine, theirs in zip(got["rows"], want["rows"], strict=True):
        for key in ("condition", "scenes", "samples", "step", "classes", "bands"):
            assert mine[key] == theirs[key], key
        assert Path(mine["checkpoint"]).resolve() == Path(theirs["checkpoint"]).resolve()
        assert mine["model"] == "predictions"  # eval's prediction manifests name no model
    assert {r["condition"]: r["samples"] for r in got["rows"]}["night"] > 0
    assert got["all_positive_iou"] == want["all_positive_iou"]
    lines = csv_path.read_text().splitlines()
    assert lines[0].startswith("checkpoint,model,condition,band") and len(lines) == 1 + 3 * 4 * 5
    # without --split: every sample of PRED (all of them val samples here), the same counts
    main(_score_args(train_inputs, evaluated["pred"], "--report", str(report)))
    assert json.loads(report.read_text())["rows"][0]["classes"] == want["rows"][0]["classes"]


def test_a_gt_folder_against_itself_scores_one_where_the_union_is_not_empty(train_inputs, tmp_path):
    report = tmp_path / "self.json"
    main(_score_args(train_inputs, train_inputs["gt"], *BANDS, "--report", str(report)))
    result = json.loads(report.read_text())
    (row,) = result["rows"]
    assert row["samples"] == 12 and row["model"] == "predictions" and result["pred_format"] == "laptnet-gt"
    assert Path(row["checkpoint"]) == Path(train_inputs["gt"]).resolve()
    groups = [row["classes"], *row["bands"].values()]
    assert any(v["union"] for g in groups for v in g.values())
    for group in groups:
        for v in group.values():
            assert v["intersection"] == v["union"]
            assert v["iou"] == (1.0 if v["union"] else None)


def test_an_unmatched_condition_warns_in_one_line_and_keeps_its_row(train_inputs, tmp_path, capsys):
    report = tmp_path / "fog.json"
    capsys.readouterr()
    main(_score_args(train_inputs, train_inputs["gt"], "--split", "val", "--condition", "all", "--condition", "fog",
                     "--report", str(report)))
    err = capsys.readouterr().err.splitlines()
    assert [line for line in err if line.startswith("warning:")] == [
        "warning: --condition fog matches no scene of --pred's samples of split 'val'; its rows have 0 samples and "
        "empty IoUs"]
    assert f"wrote the report: {report.resolve()}" in err
    rows = {r["condition"]: r for r in json.loads(report.read_text())["rows"]}
    assert rows["fog"]["samples"] == 0 and all(v["iou"] is None for v in rows["fog"]["classes"].values())
    assert rows["all"]["mean_iou"] == 1.0  # GT against itself


def test_bad_inputs_are_one_line_errors(train_inputs, evaluated, tmp_path, capsys):
    root = str(train_inputs["root"])
    gen = ["gen-gt", "--dataroot", root, "--version", VERSION, "--workers", "1"]
    main([*gen, "--out", str(tmp_path / "small"), "--xbound", "-16", "16", "1", "--ybound", "-16", "16", "1"])
    main([*gen, "--out", str(tmp_path / "vehicle"), "--xbound", "-32", "32", "1", "--ybound", "-32", "32", "1",
          "--classes", "vehicle", "--split", "val"])
    err = refused(_score_args(train_inputs, tmp_path / "small"), capsys)
    assert "grid" in err and "-16.0" in err and "-32.0" in err
    vehicle_gt = {**train_inputs, "gt": tmp_path / "vehicle"}
    err = refused(_score_args(vehicle_gt, train_inputs["gt"]), capsys)  # PRED's human etc.: not in GT
    assert "human" in err and "not in --gt" in err
    # a GT of the val samples only, every class: the train samples of PRED have no ground truth
    main([*gen, "--out", str(tmp_path / "val"), "--xbound", "-32", "32", "1", "--ybound", "-32", "32", "1",
          "--split", "val"])
    err = refused(_score_args({**train_inputs, "gt": tmp_path / "val"}, train_inputs["gt"]), capsys)
    assert err.startswith(f"error: {tmp_path / 'val' / 'manifest.json'}: no grids for 8 of the 12 samples of --pred "
                          f"{train_inputs['gt']}, e.g. ")
    err = refused(_score_args(train_inputs, train_inputs["depth"]), capsys)
    assert "laptnet-depth" in err and "--pred" in err
    err = refused(_score_args(train_inputs, tmp_path / "nothing"), capsys)
    assert "nothing" in err
    err = refused(_score_args(train_inputs, evaluated["pred"], "--split", "train"), capsys)
    assert "--split" in err and "train" in err
    err = refused(_score_args(train_inputs, evaluated["pred"], "--condition", "all", "--condition", "ALL"), capsys)
    assert "--condition" in err
    notes = tmp_path / "notes.txt"
    notes.write_text("mine")
    err = refused(_score_args(train_inputs, evaluated["pred"], "--report", str(notes)), capsys)
    assert "--report" in err and notes.read_text() == "mine"
    err = refused(_score_args(train_inputs, evaluated["pred"], "--csv", str(train_inputs["gt"] / "r.csv")), capsys)
    assert "--csv" in err and not (train_inputs["gt"] / "r.csv").exists()


def _recipe() -> str:
    text = DOCS.read_text().split("### Writing grids of another tool in the format", 1)[1]
    return re.search(r"```python\n(.*?)```", text, re.S).group(1)


def test_the_docs_recipe_writes_a_folder_score_reads(train_inputs, tmp_path):
    """The recipe of docs/eval.md, run as written on grids of numpy: an all-positive vehicle grid and the
    GT's own walkway on the night scene's samples; score reads the folder and counts them exactly."""
    from laptnet_cli.gt.format import GroundTruth

    gt = GroundTruth.open(train_inputs["gt"])
    tokens = [t for t in gt.tokens if "night" in gt.meta(t)["scene_description"].lower()]
    truth = {name: np.stack([gt.grids(t)[name] for t in tokens]) for name in ("vehicle", "walkway")}
    grids = {"vehicle": np.ones_like(truth["vehicle"]), "walkway": truth["walkway"]}
    out = tmp_path / "other-tool"
    exec(_recipe(), {"gt": Path(train_inputs["gt"]), "out": out, "tokens": tokens, "grids": grids})
    report = tmp_path / "other.json"
    main(_score_args(train_inputs, out, "--condition", "night", "--report", str(report)))
    (row,) = json.loads(report.read_text())["rows"]
    assert row["model"] == "my-tool" and row["samples"] == len(tokens) == 4
    assert row["classes"]["vehicle"] == {"intersection": int(truth["vehicle"].sum()),
                                        "union": int(truth["vehicle"].size),
                                        "iou": int(truth["vehicle"].sum()) / truth["vehicle"].size}
    assert row["classes"]["walkway"]["iou"] == 1.0
    assert GroundTruth.open(out, expected_format="laptnet-pred").classes == ("vehicle", "walkway")


def test_score_imports_no_torch(train_inputs, tmp_path):
    code = ("import sys\nfrom laptnet_cli.cli import main\ntry:\n    main(sys.argv[1:])\nexcept SystemExit as e:\n"
            "    assert not e.code, e.code\nassert 'torch' not in sys.modules, 'torch was imported'\n")
    argv = _score_args(train_inputs, train_inputs["gt"], "--report", str(tmp_path / "r.json"))
    run = subprocess.run([sys.executable, "-c", code, *argv], capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr[-2000:]
    assert json.loads((tmp_path / "r.json").read_text())["rows"][0]["samples"] == 12


SWEEP = ["--thresholds", "0.3:0.7:0.1"]


def test_score_of_a_probability_folder_equals_eval_to_the_integer(train_inputs, trained_run, evaluated, tmp_path):
    """eval --probabilities --thresholds, then score on its folder: every row equal, threshold rows, iou_max and
    threshold_max included; its logit > 0 rows (q >= 128) also equal those of eval's binary predictions."""
    out = tmp_path / "eval"
    main(stage_args("eval", train_inputs, "--checkpoint", str(trained_run / "best.pt"), *CONDITIONS, *BANDS, *SWEEP,
                    "--report", str(out / "eval.json"), "--save-predictions", str(out / "prob"), "--probabilities",
                    "--workers", "0"))
    want = json.loads((out / "eval.json").read_text())
    report = tmp_path / "score.json"
    main(_score_args(train_inputs, out / "prob", *CONDITIONS, *BANDS, *SWEEP, "--report", str(report)))
    got = json.loads(report.read_text())
    assert got["pred_packing"] == "u8-probability-row-major" and got["thresholds"] == want["thresholds"]
    assert got["threshold_selection"] == want["threshold_selection"]
    for mine, theirs, binary in zip(got["rows"], want["rows"], evaluated["report"]["rows"], strict=True):
        for key in ("condition", "samples", "classes", "bands", "mean_iou", "mean_iou_max"):
            assert mine[key] == theirs[key], key
        assert not mine["samples"] or any(v["thresholds"][0]["union"] for v in mine["classes"].values())
        for name, v in mine["classes"].items():  # the default decision, from q alone, equals the binary run's
            assert {k: v[k] for k in ("intersection", "union", "iou")} == binary["classes"][name]
    # without --thresholds: the default rows alone, equal to the binary predictions' score
    main(_score_args(train_inputs, out / "prob", *CONDITIONS, *BANDS, "--report", str(report)))
    plain = json.loads(report.read_text())
    assert "thresholds" not in plain and [r["classes"] for r in plain["rows"]] == [
        r["classes"] for r in evaluated["report"]["rows"]]
