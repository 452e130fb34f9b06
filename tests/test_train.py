"""laptnet train on the session's synthetic world: overfitting, resume == uninterrupted, LSS, torchrun.

The run's inputs (fixture ``train_inputs`` in conftest.py) are made by the real stages, so every
test goes through the same files a user would have.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from laptnet_cli.cli import main
from stage_args import stage_args
from train_by_hand import logits_of, run_start

VERSION = "v1.0-synth"
TINY = ["--encoder", "resnet18", "--encoder-width", "8", "--channels", "16", "--decoder-width", "8"]


def _train_args(inputs, out, *extra):
    return stage_args("train", inputs, "--out", str(out), *extra)


def _metrics(run):
    return [json.loads(line) for line in (Path(run) / "metrics.jsonl").read_text().splitlines()]


def _state(path):
    return torch.load(path, map_location="cpu", weights_only=True)


def test_a_small_model_overfits_a_handful_of_samples(train_inputs, tmp_path):
    run = tmp_path / "run"
    main(
        _train_args(
            train_inputs,
            run,
            *TINY,
            "--class",
            "vehicle",
            "--split",
            "val",
            "--val-split",
            "val",
            "--steps",
            "200",
            "--val-every",
            "200",
            "--batch-size",
            "4",
            "--lr",
            "3e-3",
            "--no-augment",
            "--workers",
            "0",
            "--precision",
            "fp32",
            "--pos-weight",
            "1",
        )
    )
    last = _metrics(run)[-1]
    assert last["step"] == 200
    assert last["iou"]["vehicle"] > 0.9, last
    ckpt = _state(run / "last.pt")
    for key in (
        "model_config",
        "state_dict",
        "optimizer",
        "classes",
        "grid",
        "preprocessing",
        "downsample",
        "lidar",
        "step",
    ):
        assert key in ckpt
    assert ckpt["classes"] == ["vehicle"] and ckpt["grid"]["zbound"] == [-10.0, 10.0]
    assert ckpt["grid"]["xbound"] == [-32.0, 32.0, 1.0]
    assert ckpt["preprocessing"]["final_dim"] == [64, 176]
    assert (run / "best.pt").exists() and json.loads((run / "config.json").read_text())["train_samples"] == 4


def test_resume_reaches_the_weights_of_an_uninterrupted_run(train_inputs, tmp_path):
    common = [
        *TINY,
        "--downsample",
        "16",
        "--downsample",
        "8",
        "--val-every",
        "2",
        "--batch-size",
        "2",
        "--precision",
        "fp32",
        "--seed",
        "3",
    ]
    whole, parts = tmp_path / "whole", tmp_path / "parts"
    main(_train_args(train_inputs, whole, *common, "--steps", "6", "--workers", "0"))
    main(_train_args(train_inputs, parts, *common, "--steps", "2", "--workers", "0"))
    # a second process and loader workers: the data of a step depends on neither
    main(_train_args(train_inputs, parts, "--resume", "--steps", "6", "--workers", "2"))
    a, b = _state(whole / "last.pt"), _state(parts / "last.pt")
    assert a["step"] == b["step"] == 6
    for key, value in a["state_dict"].items():
        assert torch.equal(value, b["state_dict"][key]), key
    assert [m["step"] for m in _metrics(parts)] == [2, 4, 6]
    assert [m["loss"] for m in _metrics(parts)] == [m["loss"] for m in _metrics(whole)]


def test_lss_trains_through_the_same_path(train_inputs, tmp_path):
    run = tmp_path / "lss"
    main(_train_args(train_inputs, run, "--model", "lss", *TINY, "--steps", "2", "--val-every", "2", "--workers", "0"))
    ckpt = _state(run / "last.pt")
    assert ckpt["model"] == "lss" and ckpt["model_config"]["model"] == "lss"
    assert set(_metrics(run)[-1]["iou"]) == {"vehicle", "human", "movable_object", "drivable_area", "walkway"}


@pytest.mark.parametrize("model", ["laptnet", "laptnet-pp"])  # laptnet-pp: the LiDAR points under DDP too
def test_two_gloo_ranks_under_torchrun_step_as_ddp_by_hand_and_validate_as_one_process(train_inputs, tmp_path, model):
    """2 gloo ranks, batch 1 each, 2 steps: the ranks hold identical weights; after each step the weights,
    BatchNorm buffers and Adam moments equal one process doing DDP by hand (each rank's micro-batch forward
    and backward on its own replica, the gradients averaged, clipped, one optimiser step); the step-2
    validation IoU (each rank half the val split, counts summed) equals a single-process eval of last.pt."""
    run = tmp_path / "ddp"
    flags = dict(model=model, encoder="resnet18", encoder_width=8, channels=16, decoder_width=8, steps=2,
                 val_every=2, save_every=1, batch_size=1, lr=3e-3, precision="fp32", device="cpu", workers=0)
    args = _train_args(train_inputs, run, *TINY, "--model", model, "--steps", "2", "--val-every", "2", "--save-every",
                       "1", "--batch-size", "1", "--lr", "3e-3", "--device", "cpu", "--workers", "0", "--threads",
                       "1", "--precision", "fp32")
    env = dict(os.environ, OMP_NUM_THREADS="1")
    result = subprocess.run(
        [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2", "-m", "laptnet_cli",
         *args],
        capture_output=True, text=True, env=env, timeout=300,
    )
    assert result.returncode == 0, result.stderr[-3000:]
    info = json.loads((run / "distributed.json").read_text())
    assert info["world_size"] == 2 and len(set(info["weights_sha256"])) == 1
    saved = [_state(run / "step-000001.pt"), _state(run / "last.pt")]
    assert [s["step"] for s in saved] == [1, 2]

    for step, (weights, moments) in enumerate(_ddp_by_hand(train_inputs, flags, world=2)):
        ckpt = saved[step]
        assert weights.keys() == ckpt["state_dict"].keys()
        # Exactly: one thread per process on both sides, and a/2 + b/2 is what gloo sums. (Adam's first
        # steps move a weight by ~lr whatever its gradient's size, so its moments are compared too.)
        for key, value in weights.items():
            assert torch.equal(ckpt["state_dict"][key], value), f"step {step + 1}: {key}"
        state = ckpt["optimizer"]["state"]
        assert len(state) == len(moments)
        for k, (exp_avg, exp_avg_sq) in enumerate(moments):
            assert torch.equal(state[k]["exp_avg"], exp_avg) and torch.equal(state[k]["exp_avg_sq"], exp_avg_sq), k

    # validation under torchrun == eval of the same checkpoint in one process
    report = tmp_path / "report.json"
    main(stage_args("eval", train_inputs, "--checkpoint", str(run / "last.pt"), "--split", "val", "--report",
                    str(report), "--workers", "0", "--precision", "fp32"))
    row = {r["condition"]: r for r in json.loads(report.read_text())["rows"]}["all"]
    val = _metrics(run)[-1]
    assert val["step"] == 2 and val["val_samples"] == row["samples"] > 1
    assert val["iou"] == {name: c["iou"] for name, c in row["classes"].items()}
    assert val["mean_iou"] == pytest.approx(row["mean_iou"], rel=1e-12)


def _ddp_by_hand(train_inputs, flags: dict, world: int):
    """[(weights, [(exp_avg, exp_avg_sq) per parameter])] after each of ``flags["steps"]`` steps of
    DistributedDataParallel written out in one process: every rank's replica (rank 0's buffers, as
    DDP broadcasts them) runs its own batch of the epoch order forward and backward; the gradients are
    averaged, clipped to ``grad_clip`` and given to the optimiser."""
    import copy

    start = run_start(train_inputs, flags, world)
    cfg, model = start.cfg, start.model
    params = list(model.parameters())
    # The loop's loss, clipping and (fused) Adam: their numerics are checked on their own in
    # tests/test_train_numerics.py; here what DDP adds is, and exactly.
    adam = torch.optim.Adam(params, lr=cfg.lr, weight_decay=cfg.weight_decay, fused=True)
    loss_fn = torch.nn.BCEWithLogitsLoss(pos_weight=torch.full((len(cfg.classes), 1, 1), cfg.pos_weight))
    threads, after = torch.get_num_threads(), []
    torch.set_num_threads(1)  # as each rank (--threads 1): the float sums of a step depend on the thread count
    try:
        for step in range(cfg.steps):
            replicas = [copy.deepcopy(model).train() for _ in range(world)]
            for rank, replica in enumerate(replicas):
                batch = start.ranks[rank][step]
                loss_fn(logits_of(replica, batch, cfg.downsample), batch["target"]).backward()  # (1, n, H, W)
            for k, p in enumerate(params):  # DDP's all-reduce: each rank's gradient / world, summed
                p.grad = sum(list(r.parameters())[k].grad / world for r in replicas)
            torch.nn.utils.clip_grad_norm_(params, cfg.grad_clip)
            adam.step()
            for mine, rank0 in zip(model.buffers(), replicas[0].buffers(), strict=True):
                mine.copy_(rank0)
            after.append(({k: v.detach().clone() for k, v in model.state_dict().items()},
                          [(adam.state[p]["exp_avg"].clone(), adam.state[p]["exp_avg_sq"].clone()) for p in params]))
    finally:
        torch.set_num_threads(threads)
    return after


@pytest.mark.parametrize(
    "extra, needle",
    [
        (["--class", "bicycle"], "--class"),
        (["--downsample", "4"], "--downsample"),
        (["--model", "transformer"], "--model"),
        (["--split", "nosuch"], "--split"),
        (["--steps", "2", "--epochs", "1"], "--steps"),
        (["--precision", "fp16", "--device", "cpu"], "--precision"),
    ],
)
def test_bad_options_are_one_line_errors(train_inputs, tmp_path, capsys, extra, needle):
    with pytest.raises(SystemExit) as exc:
        main(_train_args(train_inputs, tmp_path / "bad", *TINY, *extra))
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and needle in err and len(err.splitlines()) == 1
    assert not (tmp_path / "bad" / "last.pt").exists()


def test_an_existing_run_needs_resume_or_overwrite(train_inputs, tmp_path, capsys):
    run = tmp_path / "run"
    main(_train_args(train_inputs, run, *TINY, "--steps", "1", "--val-split", "", "--workers", "0"))
    with pytest.raises(SystemExit):
        main(_train_args(train_inputs, run, *TINY, "--steps", "1", "--workers", "0"))
    assert "--resume" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(_train_args(train_inputs, tmp_path / "none", "--resume"))
    assert "nothing to resume" in capsys.readouterr().err


def test_config_file_keys_are_overridden_by_flags(train_inputs, tmp_path, capsys):
    cfg = tmp_path / "train.toml"
    cfg.write_text(
        'encoder = "resnet18"\nencoder-width = 8\nchannels = 16\ndecoder_width = 8\nsteps = 1\n'
        'class = ["vehicle", "human"]\nlr = 0.5\nval_split = ""\n'
    )
    run = tmp_path / "run"
    main(_train_args(train_inputs, run, "--config", str(cfg), "--lr", "0.001", "--workers", "0"))
    saved = _state(run / "last.pt")["train_config"]
    assert saved["lr"] == 0.001 and saved["classes"] == ["vehicle", "human"] and saved["steps"] == 1
    bad = tmp_path / "bad.toml"
    bad.write_text("learning_rate = 1\n")
    capsys.readouterr()
    with pytest.raises(SystemExit) as exc:
        main(_train_args(train_inputs, tmp_path / "r2", "--config", str(bad)))
    err = capsys.readouterr().err.strip()
    assert exc.value.code == 2 and len(err.splitlines()) == 1 and str(bad) in err and "learning_rate" in err, err
    assert not (tmp_path / "r2" / "config.json").exists()


def test_epoch_order_is_a_function_of_seed_and_epoch_and_splits_ranks():
    from laptnet_cli.batches.order import EpochOrder

    shard_of = [0] * 5 + [1] * 4
    one = EpochOrder(shard_of, seed=1, batch_size=2)
    assert np.array_equal(one.epoch(3), EpochOrder(shard_of, seed=1, batch_size=2).epoch(3))
    assert not np.array_equal(one.epoch(0), one.epoch(1))
    first = one.epoch(0)[:9]
    assert sorted(first) == list(range(9))  # every sample once, then padding
    runs = [first[:5], first[5:]] if first[0] < 5 else [first[:4], first[4:]]
    assert all(len({shard_of[i] for i in run}) == 1 for run in runs)  # shard by shard
    two = EpochOrder(shard_of, seed=1, batch_size=2, world=2)
    b0, b1 = two.batch(0, 0, 0), two.batch(0, 0, 1)
    assert len(set(b0) | set(b1)) == 4
