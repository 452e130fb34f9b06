"""The threshold sweep (spec §7, ``--thresholds``) and probability folders (``--probabilities``).

q against an 80-bit reference of floor(255 sigmoid(x) + 0.5) at random logits and at every boundary;
the histogram counts against a plain loop; the range parser by hand; eval's threshold rows, iou_max and
threshold_max against an independent recount from the saved probabilities and the GT shards (pandas and
numpy, a loop over thresholds); the refusals as one-line errors.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pandas as pd
import pytest
import torch

from laptnet_cli.cli import main
from laptnet_cli.eval.thresholds import ThresholdCounts, _levels_torch, parse_thresholds, probability_levels
from stage_args import stage_args


def _reference_q(x: np.ndarray) -> np.ndarray:
    """floor(255 / (1 + exp(-x)) + 0.5) in 60-digit arithmetic (mpmath, torch's own dependency through sympy),
    127 where x == 0 (the documented exception)."""
    import mpmath

    mpmath.mp.dps = 60
    q = [int(mpmath.floor(255 / (1 + mpmath.exp(-mpmath.mpf(float(v)))) + mpmath.mpf(0.5))) for v in x]
    return np.where(x == 0, 127, np.array(q, np.int64))


def _edge_logits() -> np.ndarray:
    """Random float32 logits, the float32 values at and beside every boundary logit((k - 0.5) / 255), zeros,
    signed tiny values and far tails."""
    rng = np.random.default_rng(0)
    k = np.arange(1, 256, dtype=np.float64)
    bounds = np.log((k - 0.5) / (255.5 - k)).astype(np.float32)
    near = np.concatenate([bounds, np.nextafter(bounds, np.float32(-np.inf)), np.nextafter(bounds, np.float32(np.inf))])
    tiny = np.array([0.0, -0.0, 1e-30, -1e-30, 1e-8, -1e-8, 3e-8, -3e-8, 1e-45, -1e-45, 50, -50, 1e4, -1e4],
                    np.float32)
    return np.concatenate([rng.normal(0, 4, 3000).astype(np.float32), near, tiny])


def test_q_equals_the_rounded_sigmoid_and_q_128_is_logit_above_0():
    x = _edge_logits()
    want = _reference_q(x)
    for got in (probability_levels(x), probability_levels(torch.from_numpy(x)).numpy(),
                probability_levels(torch.from_numpy(x).to(torch.bfloat16)).numpy()):
        assert got.dtype == np.uint8
    assert np.array_equal(probability_levels(x).astype(np.int64), want)
    assert np.array_equal(probability_levels(torch.from_numpy(x)).numpy().astype(np.int64), want)
    assert np.array_equal(_levels_torch(torch.from_numpy(x)).numpy().astype(np.int64), want)  # the CUDA route
    if torch.cuda.is_available():
        assert np.array_equal(probability_levels(torch.from_numpy(x).cuda()).cpu().numpy().astype(np.int64), want)
    assert np.array_equal(probability_levels(x) >= 128, x > 0)
    assert set(np.unique(want)) == set(range(256))
    # the naive float32 route (sigmoid, then round) gives 128 at small negative logits: logit > 0 lost
    naive = np.floor(255 * torch.sigmoid(torch.tensor([-1e-8])).numpy() + 0.5)
    assert naive[0] == 128 and probability_levels(np.float32([-1e-8]))[0] == 127


@pytest.mark.parametrize("as_torch", [False, True])
def test_threshold_counts_equal_a_plain_loop(as_torch):
    """Rows, a band and an ignore mask, every level from 0 to 256, against six nested loops."""
    rng = np.random.default_rng(1)
    b, c, h, w, rows = 3, 2, 5, 6, 2
    q = rng.integers(0, 256, (b, c, h, w)).astype(np.uint8)
    q[0, 0, 0, :3] = [0, 255, 128]
    true = rng.random((b, c, h, w)) < 0.4
    rows_of = np.array([[1, 1], [1, 0], [0, 1]])
    band = np.zeros((h, w), bool)
    band[1:3, 2:5] = True
    regions = np.stack([np.ones((h, w), bool), band])
    ignore = rng.random((b, c, h, w)) < 0.2  # --min-visibility's mask: cells left out of both histograms
    counts = ThresholdCounts(rows, 2, c)
    if as_torch:
        counts.add(torch.from_numpy(q), torch.from_numpy(true), rows_of, torch.from_numpy(regions),
                   torch.from_numpy(ignore))
    else:
        counts.add(q, true, rows_of, regions, ignore)
    levels = [0, 1, 89, 128, 166, 255, 256]
    inter, union = counts.counts(levels)
    for r in range(rows):
        for m in range(2):
            for j in range(c):
                for n, k in enumerate(levels):
                    i = u = 0
                    for s in range(b):
                        if not rows_of[s, r]:
                            continue
                        for y in range(h):
                            for x in range(w):
                                if regions[m, y, x] and not ignore[s, j, y, x]:
                                    p, t = q[s, j, y, x] >= k, true[s, j, y, x]
                                    i += int(p and t)
                                    u += int(p or t)
                    assert (inter[r, m, j, n], union[r, m, j, n]) == (i, u), (r, m, j, k)


def test_the_threshold_parser():
    assert parse_thresholds("0.35:0.65:0.05") == [0.35, 0.4, 0.45, 0.5, 0.55, 0.6, 0.65]
    assert parse_thresholds("0.1:0.3:0.1") == [0.1, 0.2, 0.3]  # (0.3 - 0.1) / 0.1 = 1.999...: end kept
    assert parse_thresholds("0:1:0.25") == [0.0, 0.25, 0.5, 0.75, 1.0]
    assert parse_thresholds("0.5, 0.4,0.35") == [0.35, 0.4, 0.5]
    assert parse_thresholds("0.2,0.6:0.7:0.1") == [0.2, 0.6, 0.7]
    assert parse_thresholds("0.3:0.3:0.1") == [0.3] and parse_thresholds(None) == [] and parse_thresholds("") == []
    assert len(parse_thresholds("0:1:0.001")) == 1001
    from laptnet_cli.errors import LaptnetError

    for bad, words in [("0.5:0.4:0.1", "stop >= start"), ("0.1:0.5:0", "step > 0"), ("0.1:0.5", "start:stop:step"),
                       ("x", "expected numbers"), ("1.5", "[0, 1]"), ("-0.1", "[0, 1]"), ("0.3,0.3", "twice"),
                       ("0.3,0.2:0.4:0.1", "twice"), ("nan", "finite"), ("0:1:1e-6", "at most")]:
        with pytest.raises(LaptnetError) as exc:
            parse_thresholds(bad)
        assert str(exc.value).startswith("--thresholds: ") and words in str(exc.value), (bad, str(exc.value))


def _unpack(series, h, w):
    packed = np.stack([np.frombuffer(b, np.uint8) for b in series])
    return np.unpackbits(packed, axis=1, count=h * w).reshape(-1, h, w).astype(bool)


THRESHOLDS = "0.35:0.65:0.05"


@pytest.fixture(scope="module")
def swept(train_inputs, trained_run, tmp_path_factory):
    out = tmp_path_factory.mktemp("sweep")
    main(stage_args("eval", train_inputs, "--checkpoint", str(trained_run / "best.pt"), "--thresholds", THRESHOLDS,
                    "--condition", "all", "--condition", "night", "--distance-bands", "0,10,100", "--split",
                    "all",
                    "--save-predictions", str(out / "prob"), "--probabilities", "--report", str(out / "r.json"),
                    "--csv", str(out / "r.csv"), "--workers", "0"))
    return {"report": json.loads((out / "r.json").read_text()), "csv": out / "r.csv", "prob": out / "prob"}


def test_threshold_rows_and_iou_max_equal_a_recount_from_the_saved_probabilities(train_inputs, swept):
    result = swept["report"]
    thresholds = [0.35, 0.4, 0.45, 0.5, 0.55, 0.6, 0.65]
    assert result["thresholds"] == thresholds and "evaluated split itself" in result["threshold_selection"]
    manifest = json.loads((swept["prob"] / "manifest.json").read_text())
    assert manifest["packing"] == "u8-probability-row-major" and manifest["format"] == "laptnet-pred"
    h, w = manifest["grid"]["H"], manifest["grid"]["W"]
    pred = pd.concat([pd.read_parquet(swept["prob"] / s["file"]) for s in manifest["shards"]])
    gt_manifest = json.loads((train_inputs["gt"] / "manifest.json").read_text())
    gt = pd.concat([pd.read_parquet(train_inputs["gt"] / s["file"]) for s in gt_manifest["shards"]])
    gt = gt.set_index("sample_token").loc[pred["sample_token"]]
    night = (pred["scene_description"].str.lower().str.contains("night")).to_numpy()
    assert 0 < night.sum() < len(pred) == 12  # --split all: the two rows count different samples
    xs, ys = (np.arange(-32, 32) + 0.5, np.arange(-32, 32) + 0.5)
    near = np.hypot(xs[:, None], ys[None, :]) < 10  # band 0-10m
    rows = {r["condition"]: r for r in result["rows"]}
    checked = 0
    for condition, keep in (("all", np.ones(len(pred), bool)), ("night", night)):
        row = rows[condition]
        assert row["samples"] == int(keep.sum())
        for name, cell in row["classes"].items():
            q = np.stack([np.frombuffer(b, np.uint8).reshape(h, w) for b in pred[name]])[keep]
            t = _unpack(gt[name], h, w)[keep]
            for region, where in (("all", np.ones((h, w), bool)), ("0-10m", near)):
                target = cell if region == "all" else row["bands"][region][name]
                # the default decision: logit > 0, which the folder holds as q >= 128
                p = q >= 128
                assert (target["intersection"], target["union"]) == (int((p & t)[:, where].sum()),
                                                                     int((p | t)[:, where].sum()))
                best_iou, best_t = None, None
                assert [e["threshold"] for e in target["thresholds"]] == thresholds
                for entry, th in zip(target["thresholds"], thresholds, strict=True):
                    p = q >= math.floor(255 * th + 0.5)
                    i, u = int((p & t)[:, where].sum()), int((p | t)[:, where].sum())
                    assert (entry["intersection"], entry["union"]) == (i, u), (condition, name, region, th)
                    assert entry["iou"] == (i / u if u else None)
                    if u and (best_iou is None or i / u > best_iou):
                        best_iou, best_t = i / u, th
                    checked += 1
                assert target["iou_max"] == best_iou and target["threshold_max"] == best_t
        ious = [c["iou_max"] for c in row["classes"].values() if c["iou_max"] is not None]
        assert row["mean_iou_max"] == pytest.approx(sum(ious) / len(ious))
    assert checked == 2 * 5 * 2 * 7
    # the sweep must not be constant: the model's probabilities spread over the thresholds
    vehicle = rows["all"]["classes"]["drivable_area"]["thresholds"]
    assert len({(e["intersection"], e["union"]) for e in vehicle}) > 1


def test_the_csv_holds_every_threshold_and_names_the_max_as_chosen_on_the_split(swept):
    lines = swept["csv"].read_text().splitlines()
    assert lines[0] == ("checkpoint,model,condition,band,scenes,samples,class,intersection,union,iou,decision,"
                        "threshold")
    df = pd.read_csv(swept["csv"], keep_default_na=False)
    cells = [v for row in swept["report"]["rows"] for group in [row["classes"], *row["bands"].values()]
             for v in group.values()]
    assert len(cells) == 2 * 3 * 5 and len(df) == sum(1 + 7 + (v["threshold_max"] is not None) for v in cells)
    for row in swept["report"]["rows"]:
        for band, group in [("all", row["classes"]), *row["bands"].items()]:
            for name, cell in group.items():
                mine = df[(df.condition == row["condition"]) & (df.band == band) & (df["class"] == name)]
                assert list(mine.decision) == (["logit>0"] + ["threshold"] * 7
                                               + ["max-on-evaluated-split"] * (cell["threshold_max"] is not None))
                assert [float(t) for t in mine.threshold[1:8]] == [e["threshold"] for e in cell["thresholds"]]
                assert list(mine.intersection[1:8]) == [e["intersection"] for e in cell["thresholds"]]
                if cell["threshold_max"] is not None:
                    best = mine.iloc[-1]
                    entry = next(e for e in cell["thresholds"] if e["threshold"] == cell["threshold_max"])
                    assert float(best.threshold) == cell["threshold_max"] and best.union == entry["union"]
                    assert float(best.iou) == pytest.approx(cell["iou_max"], abs=1e-6)


def test_refusals_are_one_line(train_inputs, trained_run, swept, tmp_path, capsys):
    def refused(argv):
        capsys.readouterr()
        with pytest.raises(SystemExit) as exc:
            main(argv)
        err = capsys.readouterr().err.strip()
        assert exc.value.code == 2 and len(err.splitlines()) == 1, err
        return err

    ckpt = ["--checkpoint", str(trained_run / "best.pt")]
    assert "--probabilities" in refused(stage_args("eval", train_inputs, *ckpt, "--probabilities"))
    assert "--thresholds" in refused(stage_args("eval", train_inputs, *ckpt, "--thresholds", "0.2:0.1:0.1"))
    score = ["score", "--gt", str(train_inputs["gt"]), "--dataroot", str(train_inputs["root"]), "--version",
             "v1.0-synth", "--thresholds", "0.5"]
    err = refused([*score, "--pred", str(train_inputs["gt"]), "--report", str(tmp_path / "r.json")])
    assert "--thresholds" in err and "binary" in err and "--probabilities" in err
    assert not (tmp_path / "r.json").exists()


def test_verify_passes_the_sweep_and_the_probability_folder(swept):
    from laptnet_cli.verify import verify_output

    problems, summary = verify_output(swept["prob"])
    assert problems == [] and "laptnet-pred" in summary and "u8-probability-row-major" in summary
    problems, summary = verify_output(swept["csv"])
    assert problems == [], problems
    report = swept["csv"].parent / "r.json"
    problems, summary = verify_output(report)
    assert problems == [] and "7 threshold(s) (iou_max chosen on the split itself)" in summary


def _tamper(report: dict, edit) -> dict:
    import copy

    report = copy.deepcopy(report)
    edit(report)
    return report


def _first_swept_cell(report):
    """rows[0]'s first class whose sweep has a non-empty union, and its name."""
    for name, cell in report["rows"][0]["classes"].items():
        if cell["iou_max"] is not None and cell["thresholds"][0]["intersection"] > 0:
            return name, cell
    raise AssertionError("no class with a sweep")


def _set(entry, **kw):
    entry.update(kw)


TAMPERED = [
    ("a threshold's count, its iou kept", lambda c: _set(c["thresholds"][2], union=c["thresholds"][2]["union"] + 1),
     "threshold 0.45: iou"),
    ("iou_max not the max", lambda c: _set(c, iou_max=c["iou_max"] / 2), "is not the max of its threshold IoUs"),
    ("threshold_max of another threshold", lambda c: _set(c, threshold_max=0.99 if c["threshold_max"] != 0.99 else 0.1),
     "is not the (first) threshold of the max IoU"),
    ("a growing intersection", lambda c: _set(c["thresholds"][-1], intersection=c["thresholds"][0]["intersection"] + 1,
                                             union=c["thresholds"][0]["union"] + 10 ** 6,
                                             iou=(c["thresholds"][0]["intersection"] + 1)
                                             / (c["thresholds"][0]["union"] + 10 ** 6)),
     "intersection grows from"),
    ("a threshold left out", lambda c: c["thresholds"].pop(), "per threshold of the report (7)"),
]


@pytest.mark.parametrize("what, edit, message", TAMPERED, ids=[t[0] for t in TAMPERED])
def test_verify_catches_a_tampered_threshold_row(swept, tmp_path, what, edit, message):
    from laptnet_cli.verify import verify_output

    report = _tamper(swept["report"], lambda r: edit(_first_swept_cell(r)[1]))
    path = tmp_path / "r.json"
    path.write_text(json.dumps(report))
    problems, _ = verify_output(path)
    assert any(message in p for p in problems), problems


def test_verify_catches_a_missing_note_a_band_past_the_grid_and_a_wrong_mean(swept, tmp_path):
    from laptnet_cli.verify import verify_output

    def band_past(r):
        name, cell = _first_swept_cell(r)
        entry = r["rows"][0]["bands"]["10-100m"][name]["thresholds"][0]
        entry.update(intersection=cell["thresholds"][0]["intersection"] + 1, union=cell["thresholds"][0]["union"] + 1)
        entry["iou"] = entry["intersection"] / entry["union"]

    cases = [(lambda r: r.pop("threshold_selection"), "'threshold_selection' must say"),
             (lambda r: r.update(threshold_selection="best threshold"), "'threshold_selection' must say"),
             (lambda r: r.pop("thresholds"), "no top-level 'thresholds'"),
             (band_past, "its bands sum to more than the whole grid"),
             (lambda r: r["rows"][1].update(mean_iou_max=2.0), "mean_iou_max 2.0 is not the mean")]
    for edit, message in cases:
        path = tmp_path / "r.json"
        path.write_text(json.dumps(_tamper(swept["report"], edit)))
        problems, _ = verify_output(path)
        assert any(message in p for p in problems), (message, problems)


def test_verify_catches_a_csv_line_that_disagrees(swept, tmp_path):
    from laptnet_cli.verify import verify_output

    lines = swept["csv"].read_text().splitlines()
    k = next(n for n, line in enumerate(lines) if ",threshold,0.5" in line)
    fields = lines[k].split(",")
    fields[7], fields[8], fields[9] = "1", "3", "0.333333"  # a consistent line (I / U) with other counts
    lines[k] = ",".join(fields)
    path = tmp_path / "r.csv"
    path.write_text("\n".join(lines) + "\n")
    problems, _ = verify_output(path)
    assert problems == []  # alone, a CSV only re-sums its own lines
    bad = "\n".join(lines[:k] + [lines[k].replace(",threshold,0.5", ",best,0.5")] + lines[k + 1:]) + "\n"
    path.write_text(bad)
    assert any("decision 'best'" in p for p in verify_output(path)[0])


def test_verify_and_the_reader_catch_a_probability_folder_that_claims_bits(swept, tmp_path):
    """The manifest's packing decides the row width: q bytes (H*W) read as packed bits (H*W/8) are refused
    shard by shard; a probability packing in a GT folder is refused on open; the reader gives q and the default
    decision q >= 128."""
    import shutil

    from laptnet_cli.gt.format import GroundTruth
    from laptnet_cli.verify import verify_output

    reader = GroundTruth.open(swept["prob"], expected_format="laptnet-pred")
    token = reader.tokens[0]
    q, bits = reader.levels(token), reader.grids(token)
    assert reader.probabilities and all(np.array_equal(bits[c], q[c] >= 128) for c in reader.classes)
    assert q["drivable_area"].dtype == np.uint8 and q["drivable_area"].shape == (64, 64)
    for packing, fmt, words in (("packbits-msb-row-major", "laptnet-pred", "not 512 bytes each"),
                                ("u8-probability-row-major", "laptnet-gt", "is for predictions")):
        copy = tmp_path / fmt
        shutil.copytree(swept["prob"], copy)
        manifest = json.loads((copy / "manifest.json").read_text())
        manifest.update(packing=packing, format=fmt)
        (copy / "manifest.json").write_text(json.dumps(manifest))
        problems, _ = verify_output(copy)
        assert any(words in p for p in problems), problems


def test_a_sweep_beside_min_visibility_rows_verifies(train_inputs, swept, tmp_path):
    """score's sweep with --min-visibility 0 and 2 (two sets of rows, the CSV with both the sweep's and the
    protocol's columns): verify finds nothing wrong, and the K = 0 rows equal eval's."""
    from laptnet_cli.verify import verify_output

    report, table = tmp_path / "s.json", tmp_path / "s.csv"
    main(["score", "--gt", str(train_inputs["gt"]), "--pred", str(swept["prob"]), "--dataroot",
          str(train_inputs["root"]), "--version", "v1.0-synth", "--thresholds", THRESHOLDS, "--condition", "all",
          "--condition", "night", "--distance-bands", "0,10,100", "--min-visibility", "0", "--min-visibility", "2",
          "--report", str(report), "--csv", str(table)])
    result = json.loads(report.read_text())
    plain = [r for r in result["rows"] if r["min_visibility"] == 0]
    assert [r["classes"] for r in plain] == [r["classes"] for r in swept["report"]["rows"]]
    assert len(result["rows"]) == 4 and all("thresholds" in v for r in result["rows"] for v in r["classes"].values())
    for path in (report, table):
        problems, _ = verify_output(path)
        assert problems == [], problems
