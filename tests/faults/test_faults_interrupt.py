"""Interruption: kill -9 at points picked with a fixed seed, then re-run.

gen-gt and precompute-depth must resume to shards and a manifest byte-identical to an
uninterrupted run; training must continue from its last checkpoint to the weights (and the
metrics) of an uninterrupted run on CPU. Each run is killed twice, at two kinds of points (after
a shard or step, and in the middle of writing a shard or checkpoint), before it is let finish.
Pool workers must die with their parent, so a killed command never leaves processes (or an
open stdout) behind.
"""

from __future__ import annotations

import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from faultkit import GRID, TINY, VERSION, run_cli

KILLER = Path(__file__).with_name("killer.py")
SEED = 12  # the seed of the kill points: fixed, so a failure is reproducible


def kill_points(label: str, n: int, low: int, high: int) -> list:
    """``n`` distinct points in [low, high], a function of SEED and the stage's label."""
    return sorted(random.Random(f"{SEED}-{label}").sample(range(low, high + 1), n))


def killed(hook: str, k: int, argv: list, expect_kill: bool = True) -> subprocess.CompletedProcess:
    proc = subprocess.run([sys.executable, str(KILLER), hook, str(k), *map(str, argv)], capture_output=True,
                          text=True, timeout=300)
    if expect_kill:
        assert proc.returncode == -signal.SIGKILL, (proc.returncode, proc.stderr[-3000:])
    return proc


def folder_bytes(out: Path) -> dict:
    return {p.name: p.read_bytes() for p in sorted(out.iterdir()) if p.is_file()}


def _stage_argv(synth_root, stage: str, out: Path, workers: int) -> list:
    data = ["--dataroot", synth_root, "--version", VERSION, "--shard-size", "2", "--workers", workers]
    if stage == "gen-gt":
        return ["gen-gt", *data, *GRID, "--out", out]
    return ["precompute-depth", *data, "--final-dim", "64", "176", "--downsample", "16", "--downsample", "8",
            "--out", out]


@pytest.mark.parametrize("stage", ["gen-gt", "precompute-depth"])
def test_killed_stage_resumes_to_identical_bytes(stage, synth_root, tmp_path, capsys):
    ref, cut = tmp_path / "ref", tmp_path / "cut"
    assert run_cli(_stage_argv(synth_root, stage, ref, 1), capsys).code == 0
    first, second = kill_points(stage, 2, 1, 5)  # 12 samples in 6 shards of 2
    killed("in-shard", first, _stage_argv(synth_root, stage, cut, 1))  # torn temporary of shard `first`
    assert not (cut / "manifest.json").exists()
    assert len(list(cut.glob("part-*"))) == first - 1
    killed("after-shard", second, _stage_argv(synth_root, stage, cut, 2))  # a pool of two workers this time
    assert not (cut / "manifest.json").exists()
    outcome = run_cli(_stage_argv(synth_root, stage, cut, 1), capsys)
    assert outcome.code == 0, outcome.err
    assert "kept from an earlier run" in outcome.err
    assert folder_bytes(cut) == folder_bytes(ref)  # every shard and the manifest; no temporary left
    assert not list(cut.glob(".*.tmp-*"))


def _train_argv(train_inputs, out: Path, *extra) -> list:
    return ["train", "--dataroot", train_inputs["root"], "--version", VERSION, "--gt", train_inputs["gt"], "--depth",
            train_inputs["depth"], "--out", out, *TINY, "--batch-size", "2", "--val-every", "2", "--steps", "6",
            "--precision", "fp32", "--seed", "5", "--workers", "0", *extra]


def _weights(path: Path) -> dict:
    return torch.load(path, map_location="cpu", weights_only=True)


def _metrics(run: Path) -> list:
    import json

    return [{k: v for k, v in json.loads(line).items() if k != "samples_per_second"}
            for line in (run / "metrics.jsonl").read_text().splitlines()]


def test_killed_training_resumes_to_the_weights_of_an_uninterrupted_run(train_inputs, tmp_path, capsys):
    whole, cut = tmp_path / "whole", tmp_path / "cut"
    assert run_cli(_train_argv(train_inputs, whole), capsys).code == 0
    # forward passes: 6 training steps and 2 validation batches after steps 2, 4 and 6 (12 in all)
    (step,) = kill_points("train", 1, 3, 10)
    killed("step", step, _train_argv(train_inputs, cut))
    assert _weights(cut / "last.pt")["step"] < 6
    killed("in-checkpoint", 1, _train_argv(train_inputs, cut, "--resume"))  # torn temporary of its first checkpoint
    outcome = run_cli(_train_argv(train_inputs, cut, "--resume"), capsys)
    assert outcome.code == 0, outcome.err
    a, b = _weights(whole / "last.pt"), _weights(cut / "last.pt")
    assert a["step"] == b["step"] == 6
    for key, value in a["state_dict"].items():
        assert torch.equal(value, b["state_dict"][key]), key
    assert _weights(whole / "best.pt")["step"] == _weights(cut / "best.pt")["step"]
    assert _metrics(cut) == _metrics(whole)
    assert not list(cut.glob(".*.tmp-*"))


def test_resume_before_the_first_checkpoint_starts_over(train_inputs, tmp_path, capsys):
    run = tmp_path / "run"
    killed("step", 1, _train_argv(train_inputs, run))
    assert (run / "config.json").exists() and not (run / "last.pt").exists()
    outcome = run_cli(_train_argv(train_inputs, run, "--resume", "--steps", "2"), capsys)
    assert outcome.code == 0, outcome.err
    assert "no checkpoint yet" in outcome.err and _weights(run / "last.pt")["step"] == 2


def _children(pid: int) -> list:
    """Pids of the live processes whose parent is ``pid`` (from /proc)."""
    found = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                stat = (entry / "stat").read_text()
            except OSError:
                continue
            fields = stat.rsplit(")", 1)[1].split()
            if int(fields[1]) == pid and fields[0] != "Z":
                found.append(int(entry.name))
    return found


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


@pytest.mark.skipif(not Path("/proc").is_dir(), reason="reads the process table from /proc")
@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGTERM], ids=["kill-9", "sigterm"])
def test_workers_die_with_a_killed_parent(sig, synth_root, tmp_path):
    """gen-gt --workers 2, held while its pool is up, then killed from outside: its workers must go
    too, and its stdout must close (what ``laptnet ... | tee log`` waits for)."""
    marker = tmp_path / "held"
    argv = _stage_argv(synth_root, "gen-gt", tmp_path / "out", 2)
    env = dict(os.environ, LAPTNET_HOLD_MARKER=str(marker))
    # hold at the second lock taken: pool workers are forked after the folder is locked, so hold
    # instead in the first shard's commit, once the workers exist
    script = ("import os, sys, time\n"
              f"sys.path.insert(0, {str(KILLER.parent)!r})\n"
              "from laptnet_cli import shards\n"
              "orig = shards.ShardWriter._commit\n"
              "def held(self, *a, **k):\n"
              "    open(os.environ['LAPTNET_HOLD_MARKER'], 'w').write('x')\n"
              "    time.sleep(120)\n"
              "shards.ShardWriter._commit = held\n"
              "from laptnet_cli.cli import main\n"
              "main(sys.argv[1:])\n")
    proc = subprocess.Popen([sys.executable, "-c", script, *map(str, argv)], stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, env=env)
    try:
        deadline = time.monotonic() + 60
        while not marker.exists():
            assert proc.poll() is None and time.monotonic() < deadline, "never reached the first shard"
            time.sleep(0.05)
        workers = _children(proc.pid)
        assert len(workers) == 2, workers
        proc.send_signal(sig)
        proc.communicate(timeout=20)  # returns only once no process holds the pipe open
        deadline = time.monotonic() + 10
        while any(_alive(w) for w in workers) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not [w for w in workers if _alive(w)], "workers outlived their parent"
    finally:
        if proc.poll() is None:
            proc.kill()
        for w in _children(proc.pid):
            os.kill(w, signal.SIGKILL)
