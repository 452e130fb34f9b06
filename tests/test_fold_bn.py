"""eval --fold-bn: every BatchNorm2d of each model family folded into the conv before it gives the
unfolded logits to the documented tolerance (1e-4 x (1 + max |logit|)); and eval's report with the fold
equals validation's IoU and the unfolded eval's counts, up to the cells whose logit is within that
tolerance of 0 (counted on an unfolded forward)."""

from __future__ import annotations

import json

import pytest
import torch
from torch import nn

from laptnet_cli.cli import main
from stage_args import stage_args
from train_by_hand import logits_of, run_start

TOL = 1e-4
BASE = dict(encoder_width=8, channels=16, decoder_width=8, precision="fp32", device="cpu", workers=0, val_split="",
            steps=1, batch_size=2, augment=False)


def _randomise_batchnorm(model, seed):
    """Running statistics and affine weights far from the initial (0, 1, 1, 0): a fold of them is visible."""
    g = torch.Generator().manual_seed(seed)
    for m in model.modules():
        if isinstance(m, nn.BatchNorm2d):
            n = m.num_features
            m.running_mean.copy_(torch.randn(n, generator=g) * 0.5)
            m.running_var.copy_(torch.rand(n, generator=g) * 2 + 0.2)
            m.weight.data.copy_(torch.rand(n, generator=g) + 0.5)
            m.bias.data.copy_(torch.randn(n, generator=g) * 0.3)


@pytest.mark.parametrize("flags", [
    dict(model="laptnet", encoder="resnet18"),
    dict(model="laptnet", encoder="efficientnet-b0", encoder_width=64),
    dict(model="lss", encoder="efficientnet-b0", trunk_style="lss", encoder_width=64),
    dict(model="pointpillars", encoder="resnet18"),
], ids=["laptnet-resnet18", "laptnet-effb0", "lss-effnet-pytorch", "pointpillars"])
def test_every_batchnorm_folds_and_the_logits_stay_within_the_tolerance(train_inputs, flags):
    from laptnet_cli.model.fold import batchnorm_pairs, fold_batchnorm

    start = run_start(train_inputs, dict(BASE, **flags))
    model, batch = start.model, start.ranks[0][0]
    _randomise_batchnorm(model, 0)
    model.eval()
    with torch.no_grad():
        plain = logits_of(model, batch, start.cfg.downsample)
        pairs = batchnorm_pairs(model, lambda m: logits_of(m, batch, start.cfg.downsample))
        n_bn = sum(isinstance(m, nn.BatchNorm2d) for m in model.modules())
        assert len(pairs) == n_bn > 0, (len(pairs), n_bn)
        fold_batchnorm(model, pairs)
        assert not any(isinstance(m, nn.BatchNorm2d) for m in model.modules())
        folded = logits_of(model, batch, start.cfg.downsample)
    err = float((folded - plain).abs().max())
    assert err <= TOL * (1 + float(plain.abs().max())), err


def test_a_conv_without_batchnorm_after_it_is_left_alone():
    from laptnet_cli.model.fold import batchnorm_pairs, fold_batchnorm

    net = nn.Sequential(nn.Conv2d(3, 4, 3), nn.ReLU(), nn.BatchNorm2d(4), nn.Conv2d(4, 4, 1), nn.BatchNorm2d(4))
    _randomise_batchnorm(net, 1)
    net.eval()
    x = torch.randn(2, 3, 8, 8)
    with torch.no_grad():
        plain = net(x)
        pairs = batchnorm_pairs(net, lambda m: m(x))
        assert pairs == [("3", "4")]  # the BatchNorm after the ReLU is no conv's
        fold_batchnorm(net, pairs)
        torch.testing.assert_close(net(x), plain, rtol=1e-5, atol=1e-5)
    assert isinstance(net[2], nn.BatchNorm2d) and isinstance(net[4], nn.Identity)


def _classes(report):
    return {r["condition"]: r for r in json.loads(report.read_text())["rows"]}["all"]["classes"]


def test_eval_with_the_fold_equals_validation_and_the_unfolded_eval(train_inputs, trained_run, tmp_path, capsys):
    from laptnet_cli.batches.collate import collate_eval
    from laptnet_cli.batches.reader import EvalSamples
    from laptnet_cli.checkpoint import load_checkpoint, model_from_checkpoint

    reports = {}
    for flag in ("--fold-bn", "--no-fold-bn"):
        reports[flag] = tmp_path / f"{flag}.json"
        main(stage_args("eval", train_inputs, "--checkpoint", str(trained_run / "best.pt"), "--report",
                        str(reports[flag]), "--workers", "0", "--precision", "fp32", "--device", "cpu", flag))
    assert "evaluating unfolded" not in capsys.readouterr().err  # the fold passed its check on the first batch
    folded, plain = _classes(reports["--fold-bn"]), _classes(reports["--no-fold-bn"])
    # the cells whose unfolded logit is within the tolerance of 0, per class: the most the fold can flip
    ckpt = load_checkpoint(trained_run / "best.pt")
    model = model_from_checkpoint(ckpt, torch.device("cpu"))
    model.eval()
    classes = list(ckpt["classes"])
    from laptnet_cli.batches.inputs import open_inputs

    flags = dict(BASE, model="laptnet", encoder="resnet18", downsample=(16, 8), val_split="val")
    start = run_start(train_inputs, flags)
    inputs = open_inputs(train_inputs["root"], "v1.0-synth", train_inputs["gt"], train_inputs["depth"], start.cfg)
    near = {c: 0 for c in classes}
    samples = EvalSamples(start.ranks[0].reader, inputs.val_tokens, "stop")
    with torch.no_grad():
        for i in range(0, len(samples), 4):
            batch = collate_eval([samples[j] for j in range(i, min(i + 4, len(samples)))])
            batch.pop("index", None)
            x = logits_of(model, batch, (16, 8))
            bound = TOL * (1 + float(x.abs().max()))
            for k, c in enumerate(classes):
                near[c] += int((x[:, k].abs() <= bound).sum())
    val = json.loads((trained_run / "metrics.jsonl").read_text().splitlines()[-1])
    assert val["step"] == ckpt["step"]
    for c in classes:
        for key in ("intersection", "union"):
            assert abs(folded[c][key] - plain[c][key]) <= near[c], (c, key, folded[c], plain[c], near[c])
        if plain[c]["iou"] is not None:
            assert plain[c]["iou"] == pytest.approx(val["iou"][c], abs=1e-12), c  # eval unfolded = validation
            assert abs(folded[c]["iou"] - val["iou"][c]) <= near[c] / max(plain[c]["union"] - near[c], 1), c


def test_the_fold_applies_under_bf16_and_stays_within_its_tolerance(train_inputs):
    """eval's precision on a bf16 machine: the check must pass (a tolerance of fp32's would refuse every
    fold there), and the fp32 logits of the folded copy equal the unfolded ones to fp32's tolerance."""
    from laptnet_cli.eval.predict import FOLD_TOLERANCE, fold_checked

    start = run_start(train_inputs, dict(BASE, model="laptnet", encoder="resnet18"))
    model, batch = start.model, start.ranks[0][0]
    _randomise_batchnorm(model, 2)
    model.eval()

    def run(m):
        return logits_of(m, batch, start.cfg.downsample)

    with torch.no_grad():
        with torch.autocast("cpu", dtype=torch.bfloat16):
            plain = run(model).float()
            folded = fold_checked(model, run, plain, None, "bf16")
        assert folded is not model, "the bf16 check refused a right fold"
        with torch.autocast("cpu", dtype=torch.bfloat16):
            low = run(folded).float()
        assert float((low - plain).abs().max()) <= FOLD_TOLERANCE["bf16"] * (1 + float(plain.abs().max()))
        exact, folded32 = run(model), run(folded)
    assert float((folded32 - exact).abs().max()) <= TOL * (1 + float(exact.abs().max()))
