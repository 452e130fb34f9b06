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
    models = ("laptnet", "lss", "pointpillars")  # the default three
    for model in models:
        last, best = (load_checkpoint(out / "runs" / model / name) for name in ("last.pt", "best.pt"))
        assert last["model"] == best["model"] == model and last["step"] == 2 and 1 <= best["step"] <= 2
        assert (out / "runs" / model / "metrics.png").stat().st_size > 0
    report = json.loads((out / "report.json").read_text())
    assert report["format"] == "laptnet-eval" and report["split"] == "val"
    rows = {(r["model"], r["condition"]) for r in report["rows"]}
    assert rows == {(m, c) for m in models for c in ("all", "night", "rain")}
    for row in report["rows"]:
        assert row["samples"] > 0 and set(row["classes"]) == {"vehicle", "drivable_area"}
    assert len(list((out / "viz").glob("*.png"))) == 2  # one picture per sample, every model in it
    assert (out / "report.csv").exists()
    capsys.readouterr()
    before = (out / "report.json").stat().st_mtime_ns
    main(["demo", "--quick", "--out", str(out), "--steps", "2"])
    assert "finished earlier, kept" in capsys.readouterr().err
    assert (out / "report.json").stat().st_mtime_ns == before
    # --models adds LAPT-PP to the same folder: its run is trained and eval runs again with four rows each
    main(["demo", "--quick", "--out", str(out), "--steps", "2", "--models", "laptnet,lss,pointpillars,laptnet-pp"])
    report = json.loads((out / "report.json").read_text())
    assert {r["model"] for r in report["rows"]} == {*models, "laptnet-pp"}
    assert load_checkpoint(out / "runs" / "laptnet-pp" / "last.pt")["model"] == "laptnet-pp"


def test_demo_models_must_be_known_and_distinct(tmp_path, capsys):
    import pytest

    for models, needle in (("laptnet,bevfusion", "--models: bevfusion: expected some of"),
                           ("lss,lss", "--models: lss, lss names a model twice")):
        with pytest.raises(SystemExit) as exc:
            main(["demo", "--quick", "--out", str(tmp_path / "d"), "--models", models])
        assert exc.value.code == 2 and needle in capsys.readouterr().err
        assert not (tmp_path / "d").exists()
