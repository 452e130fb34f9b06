"""laptnet eval: IoU arithmetic by hand, conditions, and the report checked against an independent
recomputation from --save-predictions and the GT shards (read with pandas and numpy only)."""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch

from laptnet_cli.cli import main
from laptnet_cli.conditions import matches_condition
from laptnet_cli.iou import IoUCounts
from stage_args import stage_args

VERSION = "v1.0-synth"


def test_iou_is_accumulated_then_divided_not_a_mean_of_samples():
    acc = IoUCounts(2, 1, 3)
    # sample 1: class a has I=1, U=2; sample 2: I=9, U=10. Class b is empty in both; c never predicted.
    logits = torch.full((2, 3, 4, 4), -1.0)
    target = torch.zeros((2, 3, 4, 4))
    logits[0, 0, 0, :2] = 1.0
    target[0, 0, 0, 0] = 1.0  # I 1, U 2
    logits[1, 0].view(-1)[:10] = 1.0
    target[1, 0].view(-1)[:9] = 1.0  # I 9, U 10
    target[1, 2, 3, 3] = 1.0  # c: I 0, U 1
    acc.add(logits > 0, target > 0.5, rows_of=torch.tensor([[1, 1], [1, 0]]))  # row 1: sample 1 only
    assert acc.inter[0, 0].tolist() == [10, 0, 0] and acc.union[0, 0].tolist() == [12, 0, 1]
    iou = acc.iou()[0, 0]
    assert iou[0] == pytest.approx(10 / 12) and iou[0] != pytest.approx((0.5 + 0.9) / 2)
    assert np.isnan(iou[1]) and iou[2] == 0.0
    assert acc.mean_iou() == pytest.approx((10 / 12 + 0.0) / 2)
    assert acc.inter[1, 0].tolist() == [1, 0, 0] and acc.union[1, 0].tolist() == [2, 0, 0]


@pytest.mark.parametrize(
    "description, night, rain",
    [
        ("Night, after rain", True, True),
        ("Drain works near the train station", False, False),
        ("NIGHT drive; RAIN!", True, True),
        ("nightly bus, rainy", False, False),
        ("(rain) night.", True, True),
    ],
)
def test_condition_words(description, night, rain):
    assert matches_condition(description, "night") is night
    assert matches_condition(description, "rain") is rain
    assert matches_condition(description, "day") is (not night)
    assert matches_condition(description, "dry") is (not rain)


def _scene_counts(root):
    """Samples per condition from the raw tables (an independent regex, not laptnet's)."""
    vdir = Path(root) / VERSION
    scenes = {s["token"]: s for s in json.loads((vdir / "scene.json").read_text())}
    splits = json.loads((vdir / "splits.json").read_text())
    counts = {}
    for sample in json.loads((vdir / "sample.json").read_text()):
        scene = scenes[sample["scene_token"]]
        if scene["name"] not in splits["val"]:
            continue
        words = set(re.findall(r"[a-z0-9]+", scene["description"].lower()))
        for cond, ok in (
            ("all", True),
            ("night", "night" in words),
            ("rain", "rain" in words),
            ("fog", "fog" in words),
        ):
            counts[cond] = counts.get(cond, 0) + int(ok)
    return counts


def _sample_words(root) -> dict:
    """{sample token: the words of its scene's description} from the raw tables."""
    vdir = Path(root) / VERSION
    scenes = {s["token"]: s for s in json.loads((vdir / "scene.json").read_text())}
    return {sample["token"]: set(re.findall(r"[a-z0-9]+", scenes[sample["scene_token"]]["description"].lower()))
            for sample in json.loads((vdir / "sample.json").read_text())}


def _eval_args(inputs, *extra):
    return stage_args("eval", inputs, *extra)


def _unpack(series, h, w):
    packed = np.stack([np.frombuffer(b, np.uint8) for b in series])
    return np.unpackbits(packed, axis=1, count=h * w).reshape(-1, h, w).astype(bool)


def test_report_rows_counts_and_ious_match_an_independent_recomputation(train_inputs, trained_run, tmp_path):
    report, csv_path, preds = tmp_path / "report.json", tmp_path / "report.csv", tmp_path / "pred"
    main(
        _eval_args(
            train_inputs,
            "--checkpoint",
            str(trained_run / "best.pt"),
            "--condition",
            "all",
            "--condition",
            "night",
            "--condition",
            "rain",
            "--condition",
            "fog",
            "--report",
            str(report),
            "--csv",
            str(csv_path),
            "--save-predictions",
            str(preds),
            "--distance-bands",
            "0,10,20,30",  # beyond 30 m (the grid's corners reach 45 m) no band
        )
    )
    result = json.loads(report.read_text())
    assert result["format"] == "laptnet-eval" and result["format_version"] == 1 and result["split"] == "val"
    rows = {r["condition"]: r for r in result["rows"]}
    expected = _scene_counts(train_inputs["root"])
    for cond in ("all", "night", "rain"):
        assert rows[cond]["samples"] == expected[cond]
    assert rows["fog"]["samples"] == 0 and all(v["iou"] is None for v in rows["fog"]["classes"].values())

    # Recompute every count of the 'all' row from the saved predictions and the GT shards.
    pred_manifest = json.loads((preds / "manifest.json").read_text())
    assert pred_manifest["format"] == "laptnet-pred" and "checkpoint" in pred_manifest and "condition" in pred_manifest
    h, w = pred_manifest["grid"]["H"], pred_manifest["grid"]["W"]
    pred = pd.concat([pd.read_parquet(preds / s["file"]) for s in pred_manifest["shards"]])
    gt_manifest = json.loads((train_inputs["gt"] / "manifest.json").read_text())
    gt = pd.concat([pd.read_parquet(train_inputs["gt"] / s["file"]) for s in gt_manifest["shards"]])
    gt = gt.set_index("sample_token").loc[pred["sample_token"]]
    assert len(pred) == rows["all"]["samples"]
    for name, counts in rows["all"]["classes"].items():
        p, t = _unpack(pred[name], h, w), _unpack(gt[name], h, w)
        assert counts["intersection"] == int((p & t).sum()) and counts["union"] == int((p | t).sum())
        if counts["union"]:
            assert counts["iou"] == pytest.approx(counts["intersection"] / counts["union"])
        # each band by hand: the cells whose centre (xmin + (i + 0.5) dx, ymin + (j + 0.5) dy) lies lo <= r < hi
        bands = rows["all"]["bands"]
        assert list(bands) == ["0-10m", "10-20m", "20-30m"]
        (x0, _, dx), (y0, _, dy) = pred_manifest["grid"]["xbound"], pred_manifest["grid"]["ybound"]
        for band, (lo, hi) in zip(bands, [(0, 10), (10, 20), (20, 30)], strict=True):
            inside = np.zeros((h, w), bool)
            for i in range(h):
                for j in range(w):
                    inside[i, j] = lo <= math.sqrt((x0 + (i + 0.5) * dx) ** 2 + (y0 + (j + 0.5) * dy) ** 2) < hi
            got = bands[band][name]
            assert got["intersection"] == int((p & t & inside).sum()), (band, name)
            assert got["union"] == int(((p | t) & inside).sum()), (band, name)
            assert got["iou"] == (got["intersection"] / got["union"] if got["union"] else None)
        assert sum(bands[b][name]["union"] for b in bands) <= counts["union"]
    # the all-positive reference of each condition: the positive share of the GT cells of its samples
    words = _sample_words(train_inputs["root"])
    for cond in ("all", "night", "rain", "fog"):
        tokens = [tok for tok in pred["sample_token"] if cond == "all" or cond in words[tok]]
        for name in rows["all"]["classes"]:
            got = result["all_positive_iou"][cond][name]
            if not tokens:
                assert got is None, (cond, name)
                continue
            assert got == pytest.approx(_unpack(gt.loc[tokens][name], h, w).mean(), rel=1e-12), (cond, name)
    lines = csv_path.read_text().splitlines()
    assert lines[0].startswith("checkpoint,model,condition,band") and len(lines) == 1 + 4 * 4 * 5


def test_two_checkpoints_give_a_row_per_model_and_condition(train_inputs, trained_run, tmp_path, capsys):
    report = tmp_path / "r.json"
    main(
        _eval_args(
            train_inputs,
            "--checkpoint",
            str(trained_run / "best.pt"),
            "--checkpoint",
            str(trained_run / "last.pt"),
            "--condition",
            "all",
            "--condition",
            "night",
            "--report",
            str(report),
            "--split",
            "all",
        )
    )
    rows = json.loads(report.read_text())["rows"]
    assert [(Path(r["checkpoint"]).name, r["condition"]) for r in rows] == [
        ("best.pt", "all"),
        ("best.pt", "night"),
        ("last.pt", "all"),
        ("last.pt", "night"),
    ]
    assert rows[0]["samples"] == 12
    reference = json.loads(report.read_text())["all_positive_iou"]
    assert set(reference) == {"all", "night"} and 0 < reference["all"]["drivable_area"] < 1
    assert "IoU %" in capsys.readouterr().err


def test_a_checkpoint_from_another_grid_or_class_list_is_refused(train_inputs, trained_run, tmp_path, capsys):
    other = tmp_path / "gt_other"
    main(
        [
            "gen-gt",
            "--dataroot",
            str(train_inputs["root"]),
            "--version",
            VERSION,
            "--out",
            str(other),
            "--xbound",
            "-16",
            "16",
            "1",
            "--ybound",
            "-16",
            "16",
            "1",
            "--classes",
            "vehicle",
            "--workers",
            "1",
        ]
    )
    capsys.readouterr()
    with pytest.raises(SystemExit) as exc:
        main(
            [
                "eval",
                "--dataroot",
                str(train_inputs["root"]),
                "--version",
                VERSION,
                "--gt",
                str(other),
                "--depth",
                str(train_inputs["depth"]),
                "--checkpoint",
                str(trained_run / "best.pt"),
            ]
        )
    err = capsys.readouterr().err.strip()
    assert exc.value.code == 2 and len(err.splitlines()) == 1
    assert "xbound" in err and "-32.0" in err and "-16.0" in err
    with pytest.raises(SystemExit):
        main(_eval_args(train_inputs, "--checkpoint", str(trained_run / "best.pt"), "--split", "nosuch"))
    assert "--split" in capsys.readouterr().err


def test_a_truncated_checkpoint_is_a_one_line_error(train_inputs, trained_run, tmp_path, capsys):
    bad = tmp_path / "bad.pt"
    bad.write_bytes((trained_run / "best.pt").read_bytes()[:5000])
    with pytest.raises(SystemExit) as exc:
        main(_eval_args(train_inputs, "--checkpoint", str(bad)))
    err = capsys.readouterr().err.strip()
    assert exc.value.code == 2 and str(bad) in err and len(err.splitlines()) == 1
