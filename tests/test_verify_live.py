"""``laptnet verify`` on an output whose writer is still running: "being written by pid N", taken from
the lock the writer holds (laptnet_cli.shards.OutputLock, the lock train and the sharded stages take),
never "unfinished (--resume to go on)"; a lock file left by a process that ended names no writer."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap

import pytest

from laptnet_cli.shards import live_writers
from laptnet_cli.verify import verify_output

pytestmark = pytest.mark.skipif(sys.platform == "win32", reason="flock locks")

#: A writer in another process: takes the folder's lock as train / gen-gt do, then waits for stdin to close.
WRITER = textwrap.dedent("""
    import sys
    from laptnet_cli.shards import OutputLock
    lock = OutputLock(sys.argv[1], sys.argv[2], shared=sys.argv[3] == "shared").acquire()
    print("locked", flush=True)
    sys.stdin.read()
""")


class Writer:
    def __init__(self, folder, name="lock", shared=False):
        self.proc = subprocess.Popen([sys.executable, "-c", WRITER, str(folder), name, "shared" if shared else "-"],
                                     stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
        assert self.proc.stdout.readline().strip() == "locked"

    def stop(self):
        self.proc.stdin.close()
        self.proc.wait(timeout=30)


def _run_started(folder):
    """What a run at step 40 of 100 has on disk: config.json and a metrics line, no checkpoint yet."""
    folder.mkdir()
    (folder / "config.json").write_text(json.dumps({"config": {"classes": ["vehicle"]}, "total_steps": 100}))
    (folder / "metrics.jsonl").write_text(json.dumps({"step": 40, "loss": 0.5}) + "\n")


def test_a_run_being_trained_is_reported_with_its_pid(tmp_path):
    run = tmp_path / "run"
    _run_started(run)
    writer = Writer(run)
    try:
        problems, _ = verify_output(run)
        assert problems == [f"{run}: being written by pid {writer.proc.pid} (training run, step 40 of 100 in "
                            "metrics.jsonl so far); not checked: run laptnet verify again when it has ended"]
    finally:
        writer.stop()
    problems, _ = verify_output(run)  # the writer ended (its lock file stays): checked as a run
    assert not any("being written" in line for line in problems)
    assert any("last.pt: missing" in line for line in problems)


def test_a_sharded_folder_being_written_by_a_job_array(tmp_path):
    out = tmp_path / "gt"
    (out / ".laptnet").mkdir(parents=True)
    (out / ".laptnet" / "header.json").write_text(json.dumps({"format": "laptnet-gt"}))
    (out / ".laptnet" / "part-00000.json").write_text("{}")
    shared = Writer(out, "lock", shared=True)  # a job array: the folder's lock is shared (it holds no pid) ...
    job = Writer(out, "lock-job-1-of-2")  # ... and each job holds its own, with its pid
    try:
        problems, _ = verify_output(out)
        assert len(problems) == 1
        line = problems[0]
        assert line.startswith(f"{out}: being written by pid")
        assert str(job.proc.pid) in line and "(laptnet-gt, 1 shard(s) recorded done so far)" in line
        assert "unfinished" not in line
    finally:
        job.stop()
        shared.stop()
    problems, _ = verify_output(out)
    assert len(problems) == 1 and "missing; the folder is unfinished (1 shard(s) recorded done" in problems[0]


@pytest.mark.skipif(not os.path.exists("/proc/locks"), reason="the kernel's lock table is Linux's")
def test_a_stale_lock_file_naming_a_live_pid_is_no_writer(tmp_path):
    """The pid in a lock file outlives its writer and may be reused: only a held lock counts."""
    run = tmp_path / "run"
    _run_started(run)
    (run / ".laptnet").mkdir()
    (run / ".laptnet" / "lock").write_text(f"{os.getpid()}\n")  # alive, but holds no lock on it
    assert live_writers(run) == []
    problems, _ = verify_output(run)
    assert not any("being written" in line for line in problems)


def test_the_command_exits_1_for_a_run_in_progress(tmp_path):
    run = tmp_path / "run"
    _run_started(run)
    writer = Writer(run)
    try:
        code = "import sys; from laptnet_cli.cli import main; sys.argv[0] = 'laptnet'; main()"
        result = subprocess.run([sys.executable, "-c", code, "verify", str(run)], capture_output=True, text=True,
                                timeout=120)
    finally:
        writer.stop()
    assert result.returncode == 1 and result.stderr == ""
    assert result.stdout.splitlines() == [
        f"{run}: being written by pid {writer.proc.pid} (training run, step 40 of 100 in metrics.jsonl so far); not "
        "checked: run laptnet verify again when it has ended"]
