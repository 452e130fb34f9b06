"""--lr-schedule: the rate of every step, worked by hand, and what a run actually applies."""

from __future__ import annotations

import math

import pytest
import torch

from laptnet_cli.cli import main
from laptnet_cli.train.schedule import lr_factor
from stage_args import stage_args

RESNET = ["--encoder", "resnet18", "--encoder-width", "8", "--channels", "8", "--decoder-width", "8"]


def test_cosine_by_hand():
    # 40 steps: warm-up W = round(0.05 * 40) = 2 steps at 1/2 and 2/2, then (1 + cos(pi k / 39)) / 2, k = 1..38
    rates = [lr_factor("cosine", s, 40) for s in range(40)]
    assert rates[:2] == [0.5, 1.0]
    assert rates[2] == pytest.approx((1 + math.cos(math.pi / 39)) / 2, abs=1e-15)
    assert rates[-1] == pytest.approx((1 + math.cos(math.pi * 38 / 39)) / 2, abs=1e-15)
    assert 0 < rates[-1] < 2e-3  # the last step still moves the weights
    assert all(a >= b for a, b in zip(rates[1:], rates[2:], strict=False))  # falls after the warm-up
    assert rates[20] == pytest.approx(0.5, abs=0.03)  # about half way down half way through
    assert [lr_factor("cosine", s, 1) for s in range(1)] == [1.0]  # one step: its warm-up is the whole run
    assert {lr_factor("constant", s, 40) for s in range(40)} == {1.0}
    with pytest.raises(ValueError):
        lr_factor("step", 0, 10)


def _train(inputs, out, *extra):
    main(stage_args("train", inputs, "--out", str(out), *RESNET, "--batch-size", "1", "--val-every", "2",
                    "--precision", "fp32", "--seed", "3", "--lr", "0.004", "--lr-schedule", "cosine", "--workers",
                    "0", *extra))


def test_a_cosine_run_applies_the_rate_and_resumes_exactly(train_inputs, tmp_path, monkeypatch):
    from laptnet_cli.train import loop

    whole, parts = tmp_path / "whole", tmp_path / "parts"
    _train(train_inputs, whole, "--steps", "4")
    a = torch.load(whole / "last.pt", map_location="cpu", weights_only=False)
    # the rate of the step that made step 4 (warm-up: 1 step): 0.004 * (1 + cos(pi * 3 / 4)) / 2
    assert a["optimizer"]["param_groups"][0]["lr"] == pytest.approx(0.004 * (1 + math.cos(math.pi * 3 / 4)) / 2)
    assert a["train_config"]["lr_schedule"] == "cosine"

    # the same run interrupted after its checkpoint of step 2 (Ctrl-C), then resumed: every weight equal
    step = loop._train_step

    def interrupted(state, *args):
        if state.step == 2:
            raise KeyboardInterrupt
        return step(state, *args)

    monkeypatch.setattr(loop, "_train_step", interrupted)
    with pytest.raises(SystemExit):
        _train(train_inputs, parts, "--steps", "4")
    monkeypatch.setattr(loop, "_train_step", step)
    mid = torch.load(parts / "last.pt", map_location="cpu", weights_only=False)
    assert mid["step"] == 2
    assert mid["optimizer"]["param_groups"][0]["lr"] == pytest.approx(0.004 * (1 + math.cos(math.pi / 4)) / 2)
    _train(train_inputs, parts, "--resume")
    b = torch.load(parts / "last.pt", map_location="cpu", weights_only=False)
    for key, value in a["state_dict"].items():
        assert torch.equal(value, b["state_dict"][key]), key


def test_an_unknown_schedule_is_a_one_line_error(train_inputs, tmp_path, capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(stage_args("train", train_inputs, "--out", str(tmp_path / "run"), "--lr-schedule", "step"))
    assert exit_info.value.code != 0
    err = capsys.readouterr().err
    assert "--lr-schedule: 'step' is not one of constant, cosine" in err and "Traceback" not in err
