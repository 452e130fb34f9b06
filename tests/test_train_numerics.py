"""The numerics of a training step, each written out by hand: the loss (BCE with --pos-weight), the
gradient clipping (--grad-clip) and Adam's update, against what ``laptnet train`` saved after each step.

Each step's reference starts from the state the run saved after the step before (weights, Adam
moments), so float rounding never accumulates and the tolerances stay tight.
"""

from __future__ import annotations

import json

import pytest
import torch
import torch.nn.functional as F

from laptnet_cli.cli import main
from stage_args import stage_args
from train_by_hand import logits_of, run_start

BETAS, EPS = (0.9, 0.999), 1e-8  # torch.optim.Adam's defaults, which train keeps


def test_two_steps_equal_the_loss_clipping_and_adam_written_out(train_inputs, tmp_path):
    run = tmp_path / "run"
    flags = dict(model="laptnet", encoder="resnet18", encoder_width=8, channels=16, decoder_width=8, steps=2,
                 val_every=1, save_every=1, batch_size=2, lr=3e-3, weight_decay=1e-2, grad_clip=0.5, pos_weight=3.0,
                 precision="fp32", device="cpu", workers=0, val_split="", seed=5)
    main(stage_args("train", train_inputs, "--out", str(run), "--encoder", "resnet18", "--encoder-width", "8",
                    "--channels", "16", "--decoder-width", "8", "--steps", "2", "--val-every", "1", "--save-every",
                    "1", "--batch-size", "2", "--lr", "3e-3", "--weight-decay", "1e-2", "--grad-clip", "0.5",
                    "--pos-weight", "3", "--precision", "fp32", "--device", "cpu", "--workers", "0", "--val-split", "",
                    "--seed", "5"))
    losses = [json.loads(line)["loss"] for line in (run / "metrics.jsonl").read_text().splitlines()]
    saved = [torch.load(run / name, weights_only=True) for name in ("step-000001.pt", "step-000002.pt")]
    start = run_start(train_inputs, flags)
    cfg, model = start.cfg, start.model
    names = [name for name, _ in model.named_parameters()]
    weights = {name: p.detach().clone() for name, p in model.named_parameters()}
    moments = {name: (torch.zeros_like(w), torch.zeros_like(w)) for name, w in weights.items()}
    buffers = {name: b.clone() for name, b in model.named_buffers()}
    clipped = []
    for step in range(cfg.steps):
        model.load_state_dict({**weights, **buffers})
        model.train()
        batch = start.ranks[0][step]
        x, t = logits_of(model, batch, cfg.downsample).double(), batch["target"].double()  # (B, n, H, W)
        # BCE with logits and pos_weight p: -(p t log sigmoid(x) + (1 - t) log(1 - sigmoid(x))), mean of all cells
        loss = -(cfg.pos_weight * t * F.logsigmoid(x) + (1 - t) * F.logsigmoid(-x)).mean()
        assert losses[step] == pytest.approx(float(loss.detach()), rel=1e-6), f"step {step + 1}: loss"
        model.zero_grad()
        loss.backward()
        grads = {name: p.grad.double() for name, p in model.named_parameters()}
        norm = sum((g**2).sum() for g in grads.values()).sqrt()
        scale = min(1.0, cfg.grad_clip / (float(norm) + 1e-6))  # --grad-clip: the total norm, scaled down to it
        clipped.append(scale < 1)
        ckpt = saved[step]
        state = ckpt["optimizer"]["state"]
        k = step + 1
        for i, name in enumerate(names):
            w = weights[name].double()
            g = grads[name] * scale + cfg.weight_decay * w  # Adam's weight_decay: L2 added to the gradient
            m, v = moments[name]
            m, v = BETAS[0] * m + (1 - BETAS[0]) * g, BETAS[1] * v + (1 - BETAS[1]) * g**2
            got_m, got_v = state[i]["exp_avg"].double(), state[i]["exp_avg_sq"].double()
            torch.testing.assert_close(got_m, m, rtol=1e-4, atol=1e-4 * float(m.abs().max()) + 1e-12,
                                       msg=lambda s, name=name, k=k: f"step {k} {name} exp_avg: {s}")
            torch.testing.assert_close(got_v, v, rtol=1e-3, atol=1e-3 * float(v.abs().max()) + 1e-20,
                                       msg=lambda s, name=name, k=k: f"step {k} {name} exp_avg_sq: {s}")
            # the update, from the saved moments (so a gradient's rounding is not amplified by 1 / sqrt(v))
            step_size = cfg.lr / (1 - BETAS[0] ** k)
            expected = w - step_size * got_m / ((got_v / (1 - BETAS[1] ** k)).sqrt() + EPS)
            torch.testing.assert_close(ckpt["state_dict"][name].double(), expected, rtol=0, atol=1e-3 * cfg.lr,
                                       msg=lambda s, name=name, k=k: f"step {k} {name} weight: {s}")
            weights[name] = ckpt["state_dict"][name].clone()
            moments[name] = (got_m, got_v)
        buffers = {name: ckpt["state_dict"][name].clone() for name in buffers}
    assert all(clipped), "--grad-clip 0.5 should bind on both steps: the clipping is what is checked"


def test_the_fused_adam_train_uses_equals_torch_reference_adam():
    """One optimiser step of the fused kernel (device.adam_options, what train builds) against torch's
    for-loop implementation and Adam's formula by hand, with weight decay, on the third step."""
    from laptnet_cli.device import adam_options

    gen = torch.Generator().manual_seed(0)
    shapes = [(7, 3), (5,), (2, 3, 3)]
    params = {kind: [torch.nn.Parameter(torch.randn(s, generator=torch.Generator().manual_seed(i)))
                     for i, s in enumerate(shapes)] for kind in ("fused", "reference")}
    options = adam_options(torch.device("cpu"))
    assert options.get("fused") is True
    opts = {"fused": torch.optim.Adam(params["fused"], lr=1e-2, weight_decay=0.1, **options),
            "reference": torch.optim.Adam(params["reference"], lr=1e-2, weight_decay=0.1, foreach=False, fused=False)}
    by_hand = [p.detach().double().clone() for p in params["reference"]]
    m = [torch.zeros_like(w) for w in by_hand]
    v = [torch.zeros_like(w) for w in by_hand]
    for k in range(1, 4):
        grads = [torch.randn(s, generator=gen) for s in shapes]
        for kind, opt in opts.items():
            for p, g in zip(params[kind], grads, strict=True):
                p.grad = g.clone()
            opt.step()
        for i, g in enumerate(grads):
            g = g.double() + 0.1 * by_hand[i]
            m[i] = BETAS[0] * m[i] + (1 - BETAS[0]) * g
            v[i] = BETAS[1] * v[i] + (1 - BETAS[1]) * g**2
            by_hand[i] = by_hand[i] - 1e-2 / (1 - BETAS[0] ** k) * m[i] / ((v[i] / (1 - BETAS[1] ** k)).sqrt() + EPS)
    for fused, reference, hand in zip(params["fused"], params["reference"], by_hand, strict=True):
        torch.testing.assert_close(fused.detach(), reference.detach(), rtol=0, atol=1e-6)
        torch.testing.assert_close(fused.detach().double(), hand, rtol=0, atol=1e-6)


@pytest.mark.parametrize("max_norm", [1e3, 0.5, 1e-3])  # within it (no multiplication), and clipped
def test_clip_gradients_equals_torch_clip_grad_norm_to_the_bit(max_norm):
    """The loop's clipping (laptnet_cli.train.loop.clip_gradients, which skips torch's multiplication by
    exactly 1.0 on a CPU) leaves the gradients torch.nn.utils.clip_grad_norm_ leaves, bit for bit; a
    non-finite norm is torch's business too (the multiplication by NaN is kept)."""
    from laptnet_cli.train.loop import clip_gradients

    gen = torch.Generator().manual_seed(1)
    shapes = [(16, 3, 3, 3), (16,), (7, 5), (1,)]
    for poison in (False, True):
        grads = [torch.randn(s, generator=gen) for s in shapes]
        if poison:
            grads[1][3] = float("nan")
        ours, theirs = [torch.zeros(s, requires_grad=True) for s in shapes], [torch.zeros(s, requires_grad=True)
                                                                              for s in shapes]
        for a, b, g in zip(ours, theirs, grads, strict=True):
            a.grad, b.grad = g.clone(), g.clone()
        clip_gradients(ours + [torch.zeros(2, requires_grad=True)], max_norm)  # a parameter without gradient
        torch.nn.utils.clip_grad_norm_(theirs, max_norm)
        for a, b in zip(ours, theirs, strict=True):
            assert torch.equal(a.grad, b.grad) or (poison and torch.equal(a.grad.isnan(), b.grad.isnan()))
