"""eval / score --min-visibility (visibility as an ignore mask) and eval --drop-cameras (spec §5 row keys).

- the mask: every row (conditions, the all-positive reference) against an independent recount in numpy from
  the saved predictions, the GT grids and the visibility columns read with plain pyarrow;
- score on eval's saved predictions equals eval row for row, for each K, bands and threshold rows included;
- drop-cameras: the reader blanks exactly the dropped cameras (black image, empty depth), LiDAR points
  unchanged; LAPTNet with all six cameras failed predicts the same grid for every sample (it has no
  camera feature left); a LiDAR-only model's rows are identical with and without dropping;
- old GT without visibility columns, bad values: one-line errors.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from laptnet_cli.cli import main
from stage_args import refused, stage_args

VERSION = "v1.0-synth"
BOXES = ("vehicle", "human", "movable_object")
LEVELS = ["--min-visibility", "0", "--min-visibility", "2", "--min-visibility", "3"]
CONDITIONS = ["--condition", "all", "--condition", "night"]
BANDS = ["--distance-bands", "0,10,20,100"]


def _table(folder: Path) -> dict:
    """Every row of a GT-format folder by plain pyarrow: token -> {column: bytes or str}."""
    manifest = json.loads((folder / "manifest.json").read_text())
    rows = {}
    for shard in manifest["shards"]:
        for row in pq.read_table(folder / shard["file"]).to_pylist():
            rows[row["sample_token"]] = row
    return manifest, rows


def _bits(blob, h, w):
    return np.unpackbits(np.frombuffer(blob, np.uint8), count=h * w).reshape(h, w).astype(bool)


@pytest.fixture(scope="module")
def masked(train_inputs, trained_run, tmp_path_factory):
    out = tmp_path_factory.mktemp("protocols")
    main(stage_args("eval", train_inputs, "--checkpoint", str(trained_run / "best.pt"), *CONDITIONS, *BANDS, *LEVELS,
                    "--report", str(out / "eval.json"), "--csv", str(out / "eval.csv"),
                    "--save-predictions", str(out / "pred"), "--workers", "0"))
    return {"report": json.loads((out / "eval.json").read_text()), "pred": out / "pred", "out": out}


def test_the_mask_equals_an_independent_recount(train_inputs, masked):
    report = masked["report"]
    gt_manifest, gt = _table(train_inputs["gt"])
    _, pred = _table(masked["pred"])
    h, w = gt_manifest["grid"]["H"], gt_manifest["grid"]["W"]
    assert gt_manifest["visibility"]["classes"] == list(BOXES)
    classes = list(report["rows"][0]["classes"])
    assert [(r["min_visibility"], r["condition"], r["dropped_cameras"]) for r in report["rows"]] == [
        (k, c, []) for k in (0, 2, 3) for c in ("all", "night")]
    masked_cells = {}
    for row in report["rows"]:
        k = row["min_visibility"]
        tokens = [t for t in pred if row["condition"] == "all" or re.search(r"\bnight\b", gt[t]["scene_description"],
                                                                           re.I)]
        assert row["samples"] == len(tokens) > 0
        for name in classes:
            inter = union = ignored = positives = 0
            for t in tokens:
                p, y = _bits(pred[t][name], h, w), _bits(gt[t][name], h, w)
                keep = np.ones((h, w), bool)
                if name in BOXES:
                    vis = np.frombuffer(gt[t][f"visibility_{name}"], np.uint8).reshape(h, w)
                    keep = ~(y & (vis < k))
                inter += int((p & y & keep).sum())
                union += int(((p | y) & keep).sum())
                ignored += int((~keep).sum())
                positives += int((y & keep).sum())
            cell = row["classes"][name]
            assert (cell["intersection"], cell["union"]) == (inter, union), (k, row["condition"], name)
            if name not in BOXES:  # map classes are never masked
                assert ignored == 0
            masked_cells[(k, row["condition"], name)] = ignored
            reference = report["all_positive_iou_min_visibility"][str(k)] if k else report["all_positive_iou"]
            expect = positives / (len(tokens) * h * w - ignored)
            assert reference[row["condition"]][name] == pytest.approx(expect, rel=1e-12)
    # the mask bites (the synthetic world's boxes have every level), more at K = 3 than at 2
    vehicle = [masked_cells[(k, "all", "vehicle")] for k in (0, 2, 3)]
    assert vehicle[0] == 0 < vehicle[1] < vehicle[2], vehicle
    # K = 0 rows are those of an eval without --min-visibility: only the keys were added
    assert set(report["all_positive_iou_min_visibility"]) == {"2", "3"}


def test_score_equals_eval_for_each_level(train_inputs, masked, tmp_path):
    report = tmp_path / "score.json"
    main(["score", "--gt", str(train_inputs["gt"]), "--pred", str(masked["pred"]), "--dataroot",
          str(train_inputs["root"]), "--version", VERSION, *CONDITIONS, *BANDS, *LEVELS, "--report", str(report),
          "--csv", str(tmp_path / "score.csv")])
    got, want = json.loads(report.read_text()), masked["report"]
    assert len(got["rows"]) == len(want["rows"]) == 6
    for mine, theirs in zip(got["rows"], want["rows"], strict=True):
        for key in ("condition", "min_visibility", "dropped_cameras", "samples", "classes", "bands", "mean_iou"):
            assert mine[key] == theirs[key], key
    assert got["all_positive_iou"] == want["all_positive_iou"]
    assert got["all_positive_iou_min_visibility"] == want["all_positive_iou_min_visibility"]
    # bands of a masked row add up to no more than the row, and the band masks leave out the same cells
    row = want["rows"][2]
    assert sum(b["vehicle"]["union"] for b in row["bands"].values()) <= row["classes"]["vehicle"]["union"]
    # the CSV gains the two columns, and laptnet verify accepts both files
    from laptnet_cli.verify import verify_output

    lines = (masked["out"] / "eval.csv").read_text().splitlines()
    assert lines[0].endswith(",min_visibility,dropped_cameras") and lines[1].endswith(",0,")
    for path in (masked["out"] / "eval.json", masked["out"] / "eval.csv", report, tmp_path / "score.csv"):
        assert verify_output(path)[0] == [], path


def test_threshold_rows_under_the_mask_equal_between_eval_and_score(train_inputs, trained_run, tmp_path):
    """The sweep's histograms leave the masked cells out too: eval (torch) and score (numpy) agree."""
    sweep = ["--thresholds", "0.3:0.7:0.1"]
    main(stage_args("eval", train_inputs, "--checkpoint", str(trained_run / "best.pt"), "--min-visibility", "2",
                    *sweep, "--report", str(tmp_path / "eval.json"), "--save-predictions", str(tmp_path / "prob"),
                    "--probabilities", "--workers", "0"))
    main(["score", "--gt", str(train_inputs["gt"]), "--pred", str(tmp_path / "prob"), "--dataroot",
          str(train_inputs["root"]), "--version", VERSION, "--min-visibility", "2", *sweep, "--report",
          str(tmp_path / "score.json")])
    want, got = (json.loads((tmp_path / f).read_text()) for f in ("eval.json", "score.json"))
    assert [r["min_visibility"] for r in got["rows"]] == [2]
    assert got["rows"][0]["classes"] == want["rows"][0]["classes"]
    vehicle = want["rows"][0]["classes"]["vehicle"]
    assert all(e["union"] <= vehicle["thresholds"][0]["union"] for e in vehicle["thresholds"])


def test_errors_are_one_line(train_inputs, trained_run, masked, tmp_path, capsys):
    from laptnet_cli.shards import sha256_file

    ckpt = ["--checkpoint", str(trained_run / "best.pt"), "--workers", "0"]
    err = refused(stage_args("eval", train_inputs, *ckpt, "--min-visibility", "5"), capsys)
    assert "--min-visibility: expected a whole number 0-4" in err
    err = refused(stage_args("eval", train_inputs, *ckpt, "--drop-cameras", "CAM_FRONT,CAM_TOP"), capsys)
    assert "--drop-cameras: unknown camera 'CAM_TOP'" in err and "CAM_BACK_RIGHT" in err and "CAM_FRONT_LEFT" in err
    err = refused(stage_args("eval", train_inputs, *ckpt, "--drop-cameras", "none", "--drop-cameras", "CAM_BACK",
                              "--save-predictions", str(tmp_path / "p")), capsys)
    assert "--save-predictions" in err and not (tmp_path / "p").exists()
    # GT written before the visibility columns: loads, but the mask needs them
    import shutil

    old = tmp_path / "old-gt"
    shutil.copytree(train_inputs["gt"], old)
    manifest = json.loads((old / "manifest.json").read_text())
    for shard in manifest["shards"]:
        path = old / shard["file"]
        pq.write_table(pq.read_table(path).drop_columns([f"visibility_{c}" for c in BOXES]), path)
        shard["sha256"] = sha256_file(path)
    del manifest["visibility"]
    (old / "manifest.json").write_text(json.dumps(manifest))
    args = ["eval", "--dataroot", str(train_inputs["root"]), "--version", VERSION, "--gt", str(old), "--depth",
            str(train_inputs["depth"]), *ckpt]
    err = refused([*args, "--min-visibility", "2"], capsys)
    assert str(old) in err and "rerun laptnet gen-gt" in err
    main([*args, "--report", str(tmp_path / "old.json")])  # without the mask: as before
    assert json.loads((tmp_path / "old.json").read_text())["rows"][0]["classes"] == masked["report"]["rows"][0][
        "classes"]
    err = refused(["score", "--gt", str(old), "--pred", str(masked["pred"]), "--dataroot", str(train_inputs["root"]),
                    "--version", VERSION, "--min-visibility", "1"], capsys)
    assert str(old) in err and "rerun laptnet gen-gt" in err


# --- drop-cameras -----------------------------------------------------------------------------------------
def test_the_reader_blanks_exactly_the_dropped_cameras(train_inputs):
    import torch

    from laptnet_cli.batches.collate import IMAGENET_MEAN, IMAGENET_STD, collate, to_device
    from laptnet_cli.batches.reader import SampleReader
    from laptnet_cli.conventions import CAMERA_CHANNELS
    from laptnet_cli.depth.format import DepthMaps
    from laptnet_cli.gt.format import GroundTruth
    from laptnet_cli.nuscenes import NuScenesDataset

    dataset = NuScenesDataset(train_inputs["root"], VERSION)
    gt = GroundTruth.open(train_inputs["gt"])
    depth = DepthMaps.open(train_inputs["depth"])
    kw = dict(reads=("images", "depth", "points"), lidar={"nsweeps": 1, "min_distance": 0.0})
    args = (dataset, gt.out, depth.out, list(gt.classes), (16, 8), depth.preprocessing, gt.grid)
    full = SampleReader(*args, **kw)
    dropped = ("CAM_BACK_LEFT", "CAM_FRONT")  # given out of rig order, and not mirror images in it
    blank = SampleReader(*args, **kw, blank_cameras=dropped)
    token = gt.tokens[3]
    a, b = full.read(token), blank.read(token)
    gone = np.array([c in dropped for c in CAMERA_CHANNELS])
    assert a["images"][gone].any() and not b["images"][gone].any()  # black frames
    np.testing.assert_array_equal(a["images"][~gone], b["images"][~gone])
    for d in (16, 8):
        assert (a[f"depth_{d}"][gone] > 0).any() and not b[f"depth_{d}"][gone].any()  # no LiDAR depth at all
        np.testing.assert_array_equal(a[f"depth_{d}"][~gone], b[f"depth_{d}"][~gone])
    for key in ("points", "inv_intrinsics", "grid_from_cam", "target"):
        np.testing.assert_array_equal(a[key], b[key])  # LiDAR points and camera geometry untouched
    images = to_device(collate([b]), torch.device("cpu"), False)["images"][0]  # the model's normalised input
    black = (-torch.tensor(IMAGENET_MEAN) / torch.tensor(IMAGENET_STD)).view(3, 1, 1)
    assert np.flatnonzero(gone).tolist() == [1, 3]  # CAM_FRONT, CAM_BACK_LEFT
    for k in np.flatnonzero(gone):
        assert torch.allclose(images[k], black.expand_as(images[k]))


def test_laptnet_without_any_camera_has_nothing_left(train_inputs, trained_run, tmp_path):
    """All six failed: no depth, so the lift drops every camera cell; the BEV features are empty and the
    prediction is the same for every sample. One camera dropped: other rows, keyed by it."""
    from laptnet_cli.conventions import CAMERA_CHANNELS

    main(stage_args("eval", train_inputs, "--checkpoint", str(trained_run / "best.pt"), "--split", "all",
                    "--drop-cameras", ",".join(CAMERA_CHANNELS), "--save-predictions", str(tmp_path / "none"),
                    "--report", str(tmp_path / "none.json"), "--workers", "0"))
    manifest, pred = _table(tmp_path / "none")
    assert manifest["dropped_cameras"] == list(CAMERA_CHANNELS) and len(pred) == 12
    first = next(iter(pred.values()))
    assert all(row[c] == first[c] for row in pred.values() for c in manifest["classes"])
    main(stage_args("eval", train_inputs, "--checkpoint", str(trained_run / "best.pt"), "--drop-cameras", "none",
                    "--drop-cameras", "CAM_FRONT", "--report", str(tmp_path / "two.json"), "--workers", "0"))
    rows = json.loads((tmp_path / "two.json").read_text())["rows"]
    assert [r["dropped_cameras"] for r in rows] == [[], ["CAM_FRONT"]]
    main(stage_args("eval", train_inputs, "--checkpoint", str(trained_run / "best.pt"), "--report",
                    str(tmp_path / "plain.json"), "--workers", "0"))
    plain = json.loads((tmp_path / "plain.json").read_text())["rows"]
    assert rows[0]["classes"] == plain[0]["classes"] and plain[0]["dropped_cameras"] == []
    assert rows[1]["classes"] != rows[0]["classes"]


def test_a_lidar_only_model_loses_nothing(train_inputs, tmp_path):
    pp = tmp_path / "pp"
    main(["train", "--dataroot", str(train_inputs["root"]), "--version", VERSION, "--gt", str(train_inputs["gt"]),
          "--out", str(pp), "--model", "pointpillars", "--channels", "8", "--decoder-width", "8", "--steps", "2",
          "--val-every", "2", "--workers", "0"])
    report = tmp_path / "r.json"
    front = "CAM_FRONT_LEFT,CAM_FRONT,CAM_FRONT_RIGHT"
    main(["eval", "--dataroot", str(train_inputs["root"]), "--version", VERSION, "--gt", str(train_inputs["gt"]),
          "--checkpoint", str(pp), "--drop-cameras", "none", "--drop-cameras", front, "--min-visibility", "0",
          "--min-visibility", "2", "--report", str(report), "--workers", "0"])
    rows = json.loads(report.read_text())["rows"]
    assert [(r["dropped_cameras"], r["min_visibility"]) for r in rows] == [
        ([], 0), ([], 2), (["CAM_FRONT_LEFT", "CAM_FRONT", "CAM_FRONT_RIGHT"], 0),
        (["CAM_FRONT_LEFT", "CAM_FRONT", "CAM_FRONT_RIGHT"], 2)]
    assert rows[0]["classes"] == rows[2]["classes"] and rows[1]["classes"] == rows[3]["classes"]
    assert any(v["union"] for v in rows[0]["classes"].values())
