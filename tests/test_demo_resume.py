"""The demo stopped mid-training and run again: the stop's message names the demo command to rerun (the
demo has no --resume), the rerun keeps the finished stages and resumes the training from its last
checkpoint exactly (the weights equal those of a demo whose training never stopped); the quick size is
the default and --full / --size / --quick name the sizes. A tiny size (monkeypatched) keeps it fast."""

from __future__ import annotations

import json
import shutil
from dataclasses import replace

import pytest

from laptnet_cli import demo
from laptnet_cli.cli import main

TINY = replace(demo.QUICK, scenes=4, samples_per_scene=2, steps=6, encoder_width=8, channels=16, decoder_width=8)


@pytest.fixture()
def tiny(monkeypatch):
    monkeypatch.setitem(demo.SIZES, "quick", TINY)
    monkeypatch.setattr(demo, "CHECKPOINT_EVERY", 2)  # checkpoints at steps 2, 4 and 6


def _weights(path):
    from laptnet_cli.checkpoint import load_checkpoint

    ckpt = load_checkpoint(path)
    return ckpt["step"], ckpt["state_dict"]


def test_a_stopped_demo_resumes_exactly_when_run_again(tiny, tmp_path, monkeypatch, capsys):
    import torch

    from laptnet_cli.train import loop

    out = tmp_path / "demo"
    command = ["demo", "--out", str(out), "--models", "pointpillars"]
    real_step = loop._train_step

    def stop_at_five(state, *args):
        if state.step == 5:  # Ctrl-C during step 6: the last checkpoint is step 4's
            raise KeyboardInterrupt
        return real_step(state, *args)

    monkeypatch.setattr(loop, "_train_step", stop_at_five)
    with pytest.raises(SystemExit) as exc:
        main(command)
    err = capsys.readouterr().err
    assert exc.value.code == 130
    rerun = f"rerun laptnet demo --out {out} --models pointpillars to go on"
    assert f"interrupted at step 5; last checkpoint at step 4, {rerun}" in err, err
    assert "--resume" not in err
    run = out / "runs" / "pointpillars"
    assert _weights(run / "last.pt")[0] == 4 and not (out / "report.json").exists()
    # the reference: the same demo with its data stages kept, its training never stopped
    reference = tmp_path / "reference"
    shutil.copytree(out, reference)
    shutil.rmtree(reference / "runs")
    monkeypatch.setattr(loop, "_train_step", real_step)
    main(command)
    err = capsys.readouterr().err
    for stage in ("synth", "gen-gt", "precompute-depth"):
        assert f"{stage}: finished earlier, kept" in err
    assert "steps 4 -> 6" in err
    main(["demo", "--out", str(reference), "--models", "pointpillars"])
    (step, resumed), (ref_step, fresh) = _weights(run / "last.pt"), _weights(reference / "runs" / "pointpillars"
                                                                            / "last.pt")
    assert step == ref_step == 6 and resumed.keys() == fresh.keys()
    for key in resumed:
        assert torch.equal(resumed[key], fresh[key]), key
    rows = json.loads((out / "report.json").read_text())["rows"]
    assert {r["step"] for r in rows} == {6} and all(r["checkpoint"].endswith("last.pt") for r in rows)
    # the metrics lines of the resumed run are those of the reference, step for step
    steps = [json.loads(line)["step"] for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert steps == [2, 4, 6]


def test_ctrl_c_outside_training_names_the_command_too(tiny, tmp_path, monkeypatch, capsys):
    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr("laptnet_cli.synth.generate_dataset", interrupted)
    with pytest.raises(SystemExit) as exc:
        main(["demo", "--out", str(tmp_path / "d"), "--full", "--seed", "3"])
    assert exc.value.code == 130
    assert f"rerun laptnet demo --out {tmp_path / 'd'} --size full --seed 3 to go on" in capsys.readouterr().err


def test_sizes_and_their_names(tmp_path, capsys):
    assert demo.SIZES["quick"] is demo.QUICK and demo.SIZES["full"] is demo.DEFAULT
    for args in (["--full", "--quick"], ["--size", "quick", "--full"], ["--size", "huge"]):
        with pytest.raises(SystemExit) as exc:
            main(["demo", "--out", str(tmp_path / "d"), *args])
        err = capsys.readouterr().err
        assert exc.value.code == 2 and "--size" in err and len(err.strip().splitlines()) == 1, err
        assert not (tmp_path / "d").exists()
    # a folder of the full size made when it was the default ("default" in demo.json) is the full size
    old = tmp_path / "old"
    old.mkdir()
    (old / "demo.json").write_text('{"seed": 0, "size": "default"}\n')
    with pytest.raises(SystemExit):
        main(["demo", "--out", str(old)])  # the quick size: refused, naming what the folder holds
    assert "holds a demo made with {'seed': 0, 'size': 'full'}" in capsys.readouterr().err
