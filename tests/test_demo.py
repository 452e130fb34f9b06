"""laptnet demo at its smallest settings, end to end: every stage's output is valid, the report
has a row per model and condition, and a second run keeps everything."""

from __future__ import annotations

import json

from laptnet_cli.cli import main


def test_quick_demo_end_to_end_then_resumes(tmp_path, capsys):
    out = tmp_path / "demo"
    main(["demo", "--quick", "--out", str(out), "--steps", "2"])
    for stage, fmt in (("gt", "laptnet-gt"), ("depth", "laptnet-depth")):
        manifest = json.loads((out / stage / "manifest.json").read_text())
        assert manifest["format"] == fmt and manifest["rows"] > 0
    from laptnet_cli.checkpoint import load_checkpoint
    from laptnet_cli.depth.format import DepthMaps
    from laptnet_cli.gt.format import GroundTruth

    GroundTruth.open(out / "gt")  # checksums verified
    DepthMaps.open(out / "depth")
    for model in ("laptnet", "lss"):
        last, best = (load_checkpoint(out / "runs" / model / name) for name in ("last.pt", "best.pt"))
        assert last["model"] == best["model"] == model and last["step"] == 2 and 1 <= best["step"] <= 2
        assert (out / "runs" / model / "metrics.png").stat().st_size > 0
    report = json.loads((out / "report.json").read_text())
    assert report["format"] == "laptnet-eval" and report["split"] == "val"
    rows = {(r["model"], r["condition"]) for r in report["rows"]}
    assert rows == {(m, c) for m in ("laptnet", "lss") for c in ("all", "night", "rain")}
    for row in report["rows"]:
        assert row["samples"] > 0 and set(row["classes"]) == {"vehicle", "drivable_area"}
    assert len(list((out / "viz").glob("*.png"))) == 2  # one picture per sample, both models in it
    assert (out / "report.csv").exists()
    capsys.readouterr()
    before = (out / "report.json").stat().st_mtime_ns
    main(["demo", "--quick", "--out", str(out), "--steps", "2"])
    assert "finished earlier, kept" in capsys.readouterr().err
    assert (out / "report.json").stat().st_mtime_ns == before
