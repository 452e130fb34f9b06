"""--resume is exact with the defaults: EfficientNet-B0 (stochastic depth), loader workers, augmentations.

A run stopped at a checkpoint and resumed must end with every tensor of an uninterrupted run's
``last.pt`` (weights, BN buffers and the optimiser state) equal bit for bit. The ResNet-18 test of
test_train.py has no random draw in the model and loads in the training process; these runs draw
stochastic-depth masks and start DataLoader iterators with worker processes (each one draws a base
seed), which is where a resume used to depart from the uninterrupted run.
"""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time

import pytest
import torch

from laptnet_cli.cli import main
from stage_args import stage_args

#: Tiny sizes; efficientnet-b0 has its own trunk widths (the head and decoder are made small).
EFFICIENTNET = ["--encoder", "efficientnet-b0", "--channels", "8", "--decoder-width", "8", "--augment"]
RESNET = ["--encoder", "resnet18", "--encoder-width", "8", "--channels", "8", "--decoder-width", "8", "--augment"]


def _train(inputs, out, *extra):
    main(stage_args("train", inputs, "--out", str(out), "--batch-size", "1", "--val-every", "2", "--precision",
                    "fp32", "--seed", "7", *extra))


def _state(path):
    return torch.load(path, map_location="cpu", weights_only=True)


def _tensors(ckpt: dict) -> dict:
    """Every tensor of a checkpoint's model and optimiser state, by a readable name."""
    out = {f"state_dict.{k}": v for k, v in ckpt["state_dict"].items()}
    for index, state in ckpt["optimizer"]["state"].items():
        out.update({f"optimizer.{index}.{k}": v for k, v in state.items() if isinstance(v, torch.Tensor)})
    return out


@pytest.mark.parametrize("trunk", [EFFICIENTNET, RESNET], ids=["efficientnet-b0", "resnet18"])
def test_a_resumed_run_ends_with_every_tensor_of_an_uninterrupted_one(train_inputs, tmp_path, capsys, trunk):
    whole, parts = tmp_path / "whole", tmp_path / "parts"
    handler = signal.getsignal(signal.SIGTERM)
    _train(train_inputs, whole, *trunk, "--steps", "4", "--workers", "2")
    _train(train_inputs, parts, *trunk, "--steps", "2", "--workers", "2")  # stops at its checkpoint of step 2
    _train(train_inputs, parts, "--resume", "--steps", "4", "--workers", "2")
    a, b = _tensors(_state(whole / "last.pt")), _tensors(_state(parts / "last.pt"))
    assert a.keys() == b.keys() and len(a) > 100
    differ = [k for k in a if not torch.equal(a[k], b[k])]
    assert not differ, f"{len(differ)} of {len(a)} tensors differ, e.g. {differ[:3]}"

    # a --resume retry loop on a finished run: a one-line no-op, exit 0, nothing rewritten
    before = (parts / "last.pt").read_bytes()
    capsys.readouterr()
    _train(train_inputs, parts, "--resume", "--workers", "0")
    err = capsys.readouterr().err
    assert "finished at step 4 of 4; nothing to do" in err
    assert (parts / "last.pt").read_bytes() == before
    assert signal.getsignal(signal.SIGTERM) is handler  # training's SIGTERM handler is put back


def test_sigterm_says_where_the_run_stands_and_exits_143(train_inputs, tmp_path):
    """What a batch scheduler sends first, to the whole process group (the loader workers too)."""
    run = tmp_path / "run"
    argv = stage_args("train", train_inputs, "--out", str(run), *RESNET, "--batch-size", "1", "--steps", "1000",
                      "--val-every", "1", "--val-split", "", "--workers", "2")
    proc = subprocess.Popen([sys.executable, "-m", "laptnet_cli", *argv], stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True, start_new_session=True,
                            env=dict(os.environ, OMP_NUM_THREADS="1"))
    try:
        deadline = time.monotonic() + 120
        while not (run / "last.pt").exists():
            assert proc.poll() is None and time.monotonic() < deadline, proc.stderr.read()[-2000:]
            time.sleep(0.05)
        os.killpg(proc.pid, signal.SIGTERM)
        err = proc.communicate(timeout=60)[1]
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    assert proc.returncode == 143, err[-2000:]
    last = err.strip().splitlines()[-1]
    assert re.fullmatch(r"terminated at step (\d+); last checkpoint at step (\d+), --resume to go on", last), last
    assert "Traceback" not in err
