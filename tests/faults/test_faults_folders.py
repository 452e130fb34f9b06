"""Output folders under stress: two runs on one folder, read-only storage, the index cache.

Two runs writing one folder at once are refused by a lock (``OUT/.laptnet/lock``) whose holder
may die any way without blocking the next run; a finished folder on read-only storage re-runs as
a no-op; the index cache survives a bad cache folder, a damaged pickle and killed writers.
"""

from __future__ import annotations

import os
import pickle
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from faultkit import TINY, VERSION, assert_refused, copy_dataroot, edit_json, run_cli, table
from test_faults_interrupt import KILLER

from laptnet_cli.nuscenes import NuScenesDataset
from laptnet_cli.nuscenes.tables import index_cache_path


def _argv(name: str, train_inputs, trained_run, out: Path) -> list:
    data = ["--dataroot", train_inputs["root"], "--version", VERSION]
    stages = ["--gt", train_inputs["gt"], "--depth", train_inputs["depth"]]
    return {
        "gen-gt": ["gen-gt", *data, "--out", out, "--workers", "1", "--xbound", "-16", "16", "1", "--ybound", "-16",
                   "16", "1"],
        "precompute-depth": ["precompute-depth", *data, "--out", out, "--workers", "1", "--final-dim", "32", "96"],
        "coverage": ["coverage", *data, *stages, "--out", out],
        "train": ["train", *data, *stages, "--out", out, *TINY, "--steps", "1", "--val-split", "", "--workers", "0"],
        "eval": ["eval", "--checkpoint", trained_run / "best.pt", *data, *stages, "--save-predictions", out,
                 "--workers", "0"],
    }[name]


@pytest.mark.parametrize("name", ["gen-gt", "precompute-depth", "coverage", "train", "eval"])
def test_a_second_run_on_the_same_folder_is_refused_until_the_first_dies(name, train_inputs, trained_run, tmp_path,
                                                                         capsys):
    out, marker = tmp_path / "out", tmp_path / "held"
    argv = [str(a) for a in _argv(name, train_inputs, trained_run, out)]
    first = subprocess.Popen([sys.executable, str(KILLER), "hold", "1", *argv], stdout=subprocess.DEVNULL,
                             stderr=subprocess.PIPE, text=True, env=dict(os.environ, LAPTNET_HOLD_MARKER=str(marker)))
    try:
        deadline = time.monotonic() + 120
        while not marker.exists():
            assert first.poll() is None and time.monotonic() < deadline, first.stderr.read() if first.stderr else ""
            time.sleep(0.05)
        line = assert_refused(run_cli(argv, capsys), rf"{out}: another laptnet run \(pid {first.pid}\) is writing this "
                                                     r"folder \(it holds \S+/\.laptnet/lock\); wait for it to end")
        print(line)
        first.send_signal(signal.SIGKILL)  # the holder dies without releasing anything: the kernel does
        first.wait(timeout=30)
    finally:
        if first.poll() is None:
            first.kill()
            first.wait()
    outcome = run_cli(argv, capsys)
    assert outcome.code == 0, outcome.err


def test_jobs_of_an_array_share_a_folder_but_not_an_index(synth_root, tmp_path, capsys):
    from laptnet_cli.shards import lock_output_folder

    out = tmp_path / "gt"
    gt = "laptnet-gt"
    with lock_output_folder(out, gt, 0, 2), lock_output_folder(out, gt, 1, 2):  # two jobs of one array: both write
        with pytest.raises(Exception, match="another laptnet run"):
            lock_output_folder(out, gt, 0, 2).acquire()  # the same job twice: refused
        with pytest.raises(Exception, match="another laptnet run"):
            lock_output_folder(out, gt).acquire()  # a whole-folder run meanwhile: refused
    with lock_output_folder(out, gt):  # all released
        pass


def _unshare_works() -> bool:
    if shutil.which("unshare") is None:
        return False
    return subprocess.run(["unshare", "-rm", "true"], capture_output=True).returncode == 0


@pytest.mark.skipif(not _unshare_works(), reason="needs unshare -rm (a private mount namespace) for read-only storage")
def test_a_finished_folder_on_read_only_storage(synth_root, tmp_path, capsys):
    """A no-op re-run succeeds and says so; --overwrite fails naming the full path it cannot delete."""
    out = tmp_path / "gt"
    argv = ["gen-gt", "--dataroot", str(synth_root), "--version", VERSION, "--out", str(out), "--workers", "1",
            "--xbound", "-16", "16", "1", "--ybound", "-16", "16", "1"]
    assert run_cli(argv, capsys).code == 0
    before = {p: p.read_bytes() for p in out.rglob("*") if p.is_file()}

    def read_only(*extra):
        script = (f'mount --bind "{out}" "{out}" && mount -o remount,bind,ro "{out}" && exec "{sys.executable}" -m '
                  'laptnet_cli "$@"')
        return subprocess.run(["unshare", "-rm", "sh", "-c", script, "sh", *argv, *extra], capture_output=True,
                              text=True, timeout=120)

    proc = read_only()
    assert proc.returncode == 0, proc.stderr
    said = " ".join(proc.stderr.split())  # rich wraps at 80 columns off a terminal
    assert f"{out}: already finished" in said and "nothing to do" in said
    proc = read_only("--overwrite")
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    (line,) = [ln for ln in proc.stderr.splitlines() if ln.startswith("error:")]
    assert line.startswith(f"error: {out}/") and "cannot delete it to replace the run (Read-only file system)" in line
    assert {p: p.read_bytes() for p in out.rglob("*") if p.is_file()} == before


def test_cache_dir_that_is_a_file_costs_only_speed(synth_root, tmp_path, monkeypatch, capsys):
    blocker = tmp_path / "not-a-folder"
    blocker.write_text("x")
    monkeypatch.setenv("LAPTNET_CACHE_DIR", str(blocker))
    outcome = run_cli(["info", "--dataroot", synth_root, "--version", VERSION, "--no-check-files"], capsys)
    assert outcome.code == 0 and outcome.crashed is None, outcome.err


def test_a_damaged_cache_pickle_is_a_miss(synth_root, tmp_path, monkeypatch):
    monkeypatch.setenv("LAPTNET_CACHE_DIR", str(tmp_path / "cache"))
    root = copy_dataroot(synth_root, tmp_path / "data")
    NuScenesDataset(root, VERSION)  # writes the cache
    path = index_cache_path(root / VERSION)
    state = pickle.loads(path.read_bytes())
    del state["_samples"]  # a pickle of another version of the tool, or damaged
    path.write_bytes(pickle.dumps(state))
    ds = NuScenesDataset(root, VERSION)
    assert not ds.from_cache and len(ds.samples()) == 12
    assert NuScenesDataset(root, VERSION).from_cache  # and rewritten whole


def test_temporaries_of_killed_cache_writers_are_removed(synth_root, tmp_path, monkeypatch):
    monkeypatch.setenv("LAPTNET_CACHE_DIR", str(tmp_path / "cache"))
    root = copy_dataroot(synth_root, tmp_path / "data")
    path = index_cache_path(root / VERSION)
    path.parent.mkdir(parents=True)
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()  # a pid that no process has now: a writer killed mid-write
    stale = path.with_name(f".{path.name}.tmp-{dead.pid}")
    stale.write_bytes(b"half a pickle")
    old = time.time() - 3600
    os.utime(stale, (old, old))
    live = path.with_name(f".{path.name}.tmp-{os.getppid()}")  # a live writer's file: left alone
    live.write_bytes(b"being written")
    NuScenesDataset(root, VERSION)
    assert not stale.exists() and live.exists() and path.exists()


def test_an_empty_dataset_names_its_sample_table_not_split(synth_root, tmp_path, capsys):
    root = copy_dataroot(synth_root, tmp_path / "data")
    edit_json(table(root, "sample"), lambda recs: recs.clear())
    outcome = run_cli(["gen-gt", "--dataroot", root, "--version", VERSION, "--out", tmp_path / "gt"], capsys)
    assert_refused(outcome, r"sample\.json: the dataset holds no samples$", [tmp_path / "gt"])
