"""``laptnet verify DIR`` on a ``laptnet demo --out DIR`` folder: each part of its fixed layout
(docs/demo.md) is checked as ``laptnet verify PART`` would, and said per part.

The folder is put together from the session's real outputs (gen-gt, precompute-depth, a trained run)
in the demo's layout, with a hand-written report whose IoUs are worked out by hand."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from laptnet_cli.verify import verify_output


@pytest.fixture
def demo(tmp_path, train_inputs, trained_run):
    import cv2

    from laptnet_cli.checkpoint import load_checkpoint
    from laptnet_cli.eval.format import write_csv

    out = tmp_path / "demo"
    (out / ".laptnet").mkdir(parents=True)
    (out / ".laptnet" / "kind.json").write_text('{"kind": "laptnet-demo"}\n')
    (out / "demo.json").write_text('{"seed": 0, "size": "quick"}\n')
    shutil.copytree(train_inputs["root"], out / "data")
    (out / "data" / ".laptnet-demo-complete").write_text("done\n")
    shutil.copytree(train_inputs["gt"], out / "gt")
    shutil.copytree(train_inputs["depth"], out / "depth")
    shutil.copytree(trained_run, out / "runs" / "laptnet")
    step = int(load_checkpoint(out / "runs" / "laptnet" / "last.pt", check_weights=False)["step"])
    row = {"checkpoint": str(out / "runs" / "laptnet" / "last.pt"), "model": "laptnet", "condition": "all",
           "scenes": 2, "samples": 8, "step": step,
           "classes": {"vehicle": {"intersection": 1, "union": 4, "iou": 0.25}}, "mean_iou": 0.25}
    report = {"format": "laptnet-eval", "format_version": 1, "tool_version": "0.1.0", "split": "val",
              "distance_bands": [], "rows": [row], "all_positive_iou": {"all": {"vehicle": 0.1}}}
    (out / "report.json").write_text(json.dumps(report))
    write_csv(out / "report.csv", report)
    (out / "viz").mkdir()
    cv2.imwrite(str(out / "viz" / "scene-0001_0_token.png"), np.zeros((16, 16, 3), np.uint8))
    return out


def test_a_whole_demo_folder_is_ok_part_by_part(demo, capsys):
    from laptnet_cli.cli import main

    problems, summary = verify_output(demo)
    assert problems == []
    assert summary.startswith(f"{demo}: laptnet demo folder (quick size, seed 0)")
    main(["verify", str(demo)])
    lines = capsys.readouterr().out.splitlines()
    parts = [line.split(": ")[1] for line in lines]
    assert parts == [str(demo / p) for p in ("data", "gt", "depth", "runs/laptnet", "report.json", "report.csv",
                                             "report.csv", "report.json", "viz")] + [str(demo)]
    assert all(line.startswith("ok: ") for line in lines)
    assert lines[1].startswith(f"ok: {demo / 'gt'}: laptnet-gt, ") and lines[1].endswith("row counts match")
    assert lines[3].startswith(f"ok: {demo / 'runs' / 'laptnet'}: training run of laptnet at step 20 of 20")
    assert "1 PNG picture(s)" in lines[8]


def test_a_demo_that_stopped_part_way_says_what_is_missing(demo):
    shutil.rmtree(demo / "gt")
    (demo / "report.csv").unlink()
    problems, _ = verify_output(demo)
    again = f"run laptnet demo --out {demo} again to finish it"
    assert f"{demo / 'gt'}: missing (the demo stopped before gen-gt; {again})" in problems
    assert f"{demo / 'report.csv'}: missing (the demo stopped before eval; {again})" in problems
    assert len(problems) == 2


def test_a_damaged_part_is_named(demo):
    shard = next((demo / "depth").glob("part-*"))
    shard.write_bytes(shard.read_bytes()[:-10])
    report = json.loads((demo / "report.json").read_text())
    report["rows"][0]["step"] -= 1  # made from an earlier checkpoint than the run's last.pt now
    (demo / "report.json").write_text(json.dumps(report))
    problems, _ = verify_output(demo)
    assert any(line.startswith(f"{shard}: ") for line in problems)
    assert any(line.startswith(f"{demo / 'report.json'}: rows[0] is of step") and "stale" in line
               for line in problems)


def test_the_csv_must_agree_with_the_report(demo):
    lines = (demo / "report.csv").read_text().splitlines()
    lines[1] = lines[1].replace(",1,4,0.250000", ",2,8,0.250000")
    (demo / "report.csv").write_text("\n".join(lines) + "\n")
    problems, _ = verify_output(demo)
    assert len(problems) == 1
    assert problems[0].startswith(f"{demo / 'report.csv'}: checkpoint ") and "intersection, union 2, 8 where " \
        "report.json has 1, 4" in problems[0]


def test_a_demo_still_running_is_not_called_unfinished(demo):
    """A part being written: the parts of later stages are not there yet, and are not problems."""
    from laptnet_cli.shards import OutputLock

    for name in ("report.json", "report.csv"):
        (demo / name).unlink()
    shutil.rmtree(demo / "viz")
    (demo / "runs" / "laptnet" / "best.pt").unlink()
    lock = OutputLock(demo / "runs" / "laptnet").acquire()  # this process trains it
    try:
        problems, _ = verify_output(demo)
    finally:
        lock.release()
    import os

    assert len(problems) == 1
    assert problems[0].startswith(f"{demo / 'runs' / 'laptnet'}: being written by pid {os.getpid()} (training run")
