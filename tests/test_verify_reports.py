"""``laptnet verify`` on eval reports (spec §7): a report.json is checked as a report, not taken for a
checkpoint, and every IoU must re-sum from its intersection and union.

The reports here are written by hand with numbers whose IoUs are worked out by hand (3 / 4 = 0.75,
...), so a wrong sum in the checker cannot agree with a wrong sum in the fixture.
"""

from __future__ import annotations

import copy
import json

import pytest

from laptnet_cli.verify import verify_output


def _report() -> dict:
    """Two conditions of one checkpoint, two classes, two range bands (disjoint parts of the grid)."""
    def cls(i, u, iou):
        return {"intersection": i, "union": u, "iou": iou}

    row_all = {
        "checkpoint": "runs/laptnet/best.pt", "model": "laptnet", "condition": "all", "scenes": 2, "samples": 10,
        "step": 20, "classes": {"vehicle": cls(3, 4, 0.75), "drivable_area": cls(0, 0, None)},
        "mean_iou": 0.75,
        "bands": {"0-20m": {"vehicle": cls(2, 2, 1.0), "drivable_area": cls(0, 0, None)},
                  "20-50m": {"vehicle": cls(1, 2, 0.5), "drivable_area": cls(0, 0, None)}},
    }
    row_night = {
        "checkpoint": "runs/laptnet/best.pt", "model": "laptnet", "condition": "night", "scenes": 1, "samples": 5,
        "step": 20, "classes": {"vehicle": cls(1, 8, 0.125), "drivable_area": cls(5, 10, 0.5)},
        "mean_iou": 0.3125,
        "bands": {"0-20m": {"vehicle": cls(1, 4, 0.25), "drivable_area": cls(5, 6, 5 / 6)},
                  "20-50m": {"vehicle": cls(0, 4, 0.0), "drivable_area": cls(0, 4, 0.0)}},
    }
    return {"format": "laptnet-eval", "format_version": 1, "tool_version": "0.1.0", "split": "val",
            "distance_bands": ["0-20m", "20-50m"], "rows": [row_all, row_night],
            "all_positive_iou": {"all": {"vehicle": 0.01, "drivable_area": 0.4},
                                 "night": {"vehicle": 0.02, "drivable_area": None}}}


def _write(tmp_path, report, name="report.json"):
    path = tmp_path / name
    path.write_text(json.dumps(report, indent=2))
    return path


def test_a_whole_report_is_ok_and_named_as_a_report(tmp_path):
    path = _write(tmp_path, _report())
    problems, summary = verify_output(path)
    assert problems == []
    assert summary.startswith(f"{path}: laptnet-eval report of split 'val', 2 row(s) (1 checkpoint(s) x all, night)")
    assert "2 range band(s)" in summary and "checkpoint of" not in summary


def _tampered(edit):
    report = copy.deepcopy(_report())
    edit(report)
    return report


BROKEN = [
    ("wrong iou", lambda r: r["rows"][0]["classes"]["vehicle"].update(iou=0.7),
     "rows[0] (runs/laptnet/best.pt, all), class 'vehicle': iou 0.7 is not intersection / union = 3/4 = 0.750000"),
    ("iou where union is 0", lambda r: r["rows"][0]["classes"]["drivable_area"].update(iou=0.0),
     "class 'drivable_area': iou 0.0 where union is 0 (must be null)"),
    ("null iou of a non-empty union", lambda r: r["rows"][1]["classes"]["vehicle"].update(iou=None),
     "rows[1] (runs/laptnet/best.pt, night), class 'vehicle': iou None is not a number"),
    ("intersection over union", lambda r: r["rows"][1]["classes"]["vehicle"].update(intersection=9, iou=9 / 8),
     "class 'vehicle': intersection 9 exceeds union 8"),
    ("negative count", lambda r: r["rows"][1]["classes"]["vehicle"].update(union=-8),
     "intersection and union must be integers >= 0"),
    ("float count", lambda r: r["rows"][1]["classes"]["vehicle"].update(union=8.0),
     "intersection and union must be integers >= 0"),
    ("wrong band iou", lambda r: r["rows"][1]["bands"]["0-20m"]["drivable_area"].update(iou=0.8),
     "band '0-20m', class 'drivable_area': iou 0.8 is not intersection / union = 5/6 = 0.833333"),
    ("bands summing past the grid", lambda r: r["rows"][0]["bands"]["20-50m"]["vehicle"].update(
        intersection=2, union=3, iou=2 / 3), "class 'vehicle': its bands sum to more than the whole grid"),
    ("wrong mean", lambda r: r["rows"][1].update(mean_iou=0.5), "mean_iou 0.5 is not the mean of its class IoUs"),
    ("format version", lambda r: r.update(format_version=2), "format_version 2, expected 1"),
    ("no split", lambda r: r.pop("split"), "'split' must be a string"),
    ("no rows", lambda r: r.update(rows=[]), "'rows' must be a non-empty list"),
    ("row without classes", lambda r: r["rows"][0].pop("classes"), "'classes' must be a non-empty object"),
    ("samples as text", lambda r: r["rows"][0].update(samples="10"), "'samples' must be an integer >= 0"),
    ("bands not the report's", lambda r: r.update(distance_bands=["0-10m", "10-50m"]),
     "differ from the report's distance_bands"),
    ("twice the same row", lambda r: r["rows"].append(copy.deepcopy(r["rows"][0])),
     "rows[2] (runs/laptnet/best.pt, all): a second row of the same checkpoint, condition, min_visibility"),
    ("min_visibility out of range", lambda r: r["rows"][0].update(min_visibility=5),
     "'min_visibility' must be a whole number 0-4"),
    ("unknown dropped camera", lambda r: r["rows"][0].update(dropped_cameras=["CAM_TOP"]),
     "'dropped_cameras' must be a list of distinct camera channels"),
    ("masked all-positive key", lambda r: r.update(all_positive_iou_min_visibility={"7": {}}),
     "'all_positive_iou_min_visibility' must be an object of K (1-4)"),
    ("all-positive above 1", lambda r: r["all_positive_iou"]["all"].update(vehicle=1.5),
     "all_positive_iou 'all', class 'vehicle': 1.5 is not a fraction"),
]


@pytest.mark.parametrize("edit, expected", [b[1:] for b in BROKEN], ids=[b[0] for b in BROKEN])
def test_a_report_that_does_not_re_sum_is_refused_naming_the_row(tmp_path, edit, expected):
    path = _write(tmp_path, _tampered(edit))
    problems, _ = verify_output(path)
    assert problems, "the tampered report passed"
    assert all(line.startswith(f"{path}: ") for line in problems)
    assert any(expected in line for line in problems), problems


def test_json_that_is_no_eval_report_is_not_read_as_a_checkpoint(tmp_path):
    other = _write(tmp_path, {"format": "laptnet-gt", "rows": 3}, "manifest-copy.json")
    problems, _ = verify_output(other)
    assert problems == [f"{other}: not a laptnet eval report (format 'laptnet-gt', expected 'laptnet-eval')"]
    cut = tmp_path / "cut.json"
    cut.write_text(json.dumps(_report())[:200])
    problems, _ = verify_output(cut)
    assert len(problems) == 1 and problems[0].startswith(f"{cut}: not valid JSON (")
    assert "checkpoint" not in problems[0] and "torch" not in problems[0]


def test_the_csv_that_eval_writes_re_sums(tmp_path):
    from laptnet_cli.eval.format import write_csv

    path = tmp_path / "report.csv"
    write_csv(path, _report())
    problems, summary = verify_output(path)
    # 2 rows x (all + 2 bands) x 2 classes
    assert problems == [] and summary.startswith(f"{path}: laptnet eval CSV, 12 line(s)")
    lines = path.read_text().splitlines()
    assert lines[1].endswith(",vehicle,3,4,0.750000")
    lines[1] = lines[1].replace("0.750000", "0.700000")
    lines[2] = lines[2][: lines[2].rindex(",")] + ",0.1"  # drivable_area, union 0: the iou must be empty
    lines.append(lines[3])
    path.write_text("\n".join(lines) + "\n")
    problems, _ = verify_output(path)
    assert [p.split(": ", 2)[1] for p in problems] == ["line 2", "line 3", "line 14"]
    assert "iou '0.700000' is not intersection / union = 3/4 = 0.750000" in problems[0]
    assert "iou '0.1' where union is 0 (must be empty)" in problems[1]
    assert "a second line of checkpoint runs/laptnet/best.pt, condition all, band 0-20m, class vehicle" in problems[2]


def test_the_command_prints_one_line_per_problem_and_exits_1(tmp_path, capsys):
    from laptnet_cli.cli import main

    good = _write(tmp_path, _report())
    main(["verify", str(good)])  # exit status 0: main returns
    out = capsys.readouterr().out
    assert out.startswith(f"ok: {good}: laptnet-eval report")
    bad = _write(tmp_path, _tampered(lambda r: r["rows"][0]["classes"]["vehicle"].update(iou=0.7)), "bad.json")
    with pytest.raises(SystemExit) as exit_:
        main(["verify", str(bad)])
    captured = capsys.readouterr()
    assert exit_.value.code == 1 and "Traceback" not in captured.err
    assert captured.out.splitlines() == [
        f"{bad}: rows[0] (runs/laptnet/best.pt, all), class 'vehicle': iou 0.7 is not intersection / union = 3/4 = "
        "0.750000", f"1 problem(s) in {bad}"]
