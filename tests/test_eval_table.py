"""The eval/score table (issue 23): rows name the run folder, a mean IoU column, the range bands as one
table, the outputs named after it, and a one-line warning for a condition no scene matches."""

from __future__ import annotations

import io
import json

from rich.console import Console

from laptnet_cli.cli import main
from laptnet_cli.eval.format import mean_iou
from laptnet_cli.eval.table import checkpoint_labels, print_table
from stage_args import stage_args


def _classes(**ious):
    return {c: {"intersection": 0, "union": 0 if v is None else 1, "iou": v} for c, v in ious.items()}


def _result(checkpoints, bands=True):
    rows = []
    for ckpt in checkpoints:
        for condition in ("all", "night"):
            row = {"checkpoint": ckpt, "model": "laptnet", "condition": condition, "scenes": 1, "samples": 4,
                   "classes": _classes(vehicle=0.25, human=None, walkway=0.5)}
            if bands:
                row["bands"] = {b: _classes(vehicle=0.1, human=None, walkway=0.3) for b in ("0-10m", "10-20m")}
            rows.append(row)
    return {"split": "val", "raster_rule": "exact", "rows": rows,
            "all_positive_iou": {"all": {"vehicle": 0.02, "human": 0.0, "walkway": 0.1}}}


def _printed(result) -> str:
    console = Console(file=io.StringIO(), width=200)
    print_table(result, console)
    return console.file.getvalue()


def test_checkpoint_labels_are_the_run_folder_and_file_or_the_shortest_distinct_suffix():
    assert checkpoint_labels(["/x/runs/laptnet/best.pt"]) == {"/x/runs/laptnet/best.pt": "laptnet/best.pt"}
    assert list(checkpoint_labels(["/r/a/best.pt", "/r/b/best.pt"]).values()) == ["a/best.pt", "b/best.pt"]
    assert list(checkpoint_labels(["/r/run/best.pt", "/r/run/last.pt"]).values()) == ["run/best.pt", "run/last.pt"]
    assert list(checkpoint_labels(["/p/one/run/best.pt", "/p/two/run/best.pt"]).values()) == [
        "one/run/best.pt", "two/run/best.pt"]


def test_mean_iou_is_over_the_classes_with_a_defined_iou():
    assert mean_iou(_classes(vehicle=0.25, human=None, walkway=0.5)) == 0.375
    assert mean_iou(_classes(vehicle=None)) is None


def test_the_table_names_the_run_shows_the_mean_and_the_bands_as_one_table():
    text = _printed(_result(["/r/one/run/best.pt", "/r/two/run/best.pt"]))
    assert "one/run/best.pt" in text and "two/run/best.pt" in text
    assert "mean IoU" in text
    lines = [line for line in text.splitlines() if "one/run/best.pt" in line]
    assert len(lines) == 2 + 4  # two condition rows, then (condition x band) rows of the bands table
    assert all("37.5" in line for line in lines[:2])  # mean of 25 and 50; human (empty union) left out
    assert all("20.0" in line for line in lines[2:])  # the bands' mean of 10 and 30
    assert text.count("IoU % by range band") == 1 and "0-10m" in text and "10-20m" in text
    assert "laptnet night 0-10m:" not in text  # no loose line per band any more
    reference = [line for line in text.splitlines() if "all-positive" in line]
    assert len(reference) == 1 and reference[0].split()[-2] == "4.0"  # the all-positive mean of 2, 0 and 10
    assert "IoU % by range band" not in _printed(_result(["/r/run/best.pt"], bands=False))


def test_eval_prints_the_run_warns_of_an_unmatched_condition_and_names_its_outputs(
    train_inputs, trained_run, tmp_path, capsys, monkeypatch
):
    monkeypatch.setenv("COLUMNS", "200")  # the table's cells unwrapped
    report, csv_path = tmp_path / "r.json", tmp_path / "r.csv"
    capsys.readouterr()
    main(stage_args("eval", train_inputs, "--checkpoint", str(trained_run / "best.pt"), "--condition", "all",
                    "--condition", "fog", "--distance-bands", "0,10,20,32", "--report", str(report), "--csv",
                    str(csv_path), "--workers", "0"))
    err = capsys.readouterr().err
    warnings = [line for line in err.splitlines() if line.startswith("warning:")]
    assert warnings == ["warning: --condition fog matches no scene of split 'val'; its rows have 0 samples and "
                        "empty IoUs"]
    assert f"{trained_run.name}/best.pt" in err and "mean IoU" in err and "IoU % by range band" in err
    assert f"wrote the report: {report.resolve()}" in err.splitlines()
    assert f"wrote the CSV: {csv_path.resolve()}" in err.splitlines()
    assert err.index("wrote the report") > err.index("IoU % by range band")
    rows = {r["condition"]: r for r in json.loads(report.read_text())["rows"]}
    assert rows["fog"]["samples"] == 0 and rows["fog"]["mean_iou"] is None
    defined = [v["iou"] for v in rows["all"]["classes"].values() if v["iou"] is not None]
    assert abs(rows["all"]["mean_iou"] - sum(defined) / len(defined)) < 1e-12


def test_evaluate_without_summary_prints_no_table_for_the_demo_to_print_once(train_inputs, trained_run, tmp_path):
    from laptnet_cli.eval.inputs import EvalOptions
    from laptnet_cli.eval.stage import evaluate

    console = Console(file=io.StringIO(), width=200)
    opts = EvalOptions([trained_run / "best.pt"], train_inputs["root"], "v1.0-synth", train_inputs["gt"],
                       train_inputs["depth"], report=tmp_path / "r.json", workers=0)
    result = evaluate(opts, console=console, summary=False)
    printed = console.file.getvalue()
    assert "IoU %" not in printed and "wrote the report" not in printed and result["rows"][0]["samples"] > 0
