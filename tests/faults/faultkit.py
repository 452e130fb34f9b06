"""Tools of the fault-injection suite: copies of the session dataset to damage, the commands run
against them, and what a refusal must look like.

A copy shares the session's images and LiDAR files through hard links (cheap), with its own
tables and maps; every damage *replaces* a file (unlink, then write) so that a hard-linked
original is never touched.
"""

from __future__ import annotations

import json
import os
import re
import shutil
from dataclasses import dataclass, field
from pathlib import Path

VERSION = "v1.0-synth"
GRID = ["--xbound", "-32", "32", "1", "--ybound", "-32", "32", "1"]
TINY = ["--encoder", "resnet18", "--encoder-width", "8", "--channels", "16", "--decoder-width", "8",
        "--downsample", "16", "--downsample", "8"]  # what the session's trained_run was trained with


# --- copies and damage --------------------------------------------------------------------------
def copy_dataroot(src: Path, dst: Path) -> Path:
    """A damageable copy of a dataset: tables and maps copied, sensor files hard-linked."""
    src, dst = Path(src), Path(dst)
    dst.mkdir(parents=True)
    for entry in src.iterdir():
        link = entry.name in ("samples", "sweeps")
        shutil.copytree(entry, dst / entry.name, copy_function=os.link if link else shutil.copy2)
    return dst


def copy_folder(src: Path, dst: Path) -> Path:
    """A copy of an output folder (GT, depth, run) that may be damaged."""
    shutil.copytree(src, dst)
    return Path(dst)


def replace_bytes(path: Path, data: bytes) -> None:
    """Give ``path`` new contents without writing through a hard link to a shared original."""
    path = Path(path)
    path.unlink()
    path.write_bytes(data)


def truncate(path: Path, keep: int | float = 0.5) -> None:
    """Keep the first ``keep`` bytes (a fraction when < 1) of a file."""
    data = Path(path).read_bytes()
    n = int(len(data) * keep) if isinstance(keep, float) else keep
    replace_bytes(path, data[:n])


def flip_byte(path: Path, at: float = 0.5) -> None:
    data = bytearray(Path(path).read_bytes())
    data[int(len(data) * at)] ^= 0xFF
    replace_bytes(path, bytes(data))


def edit_json(path: Path, edit) -> None:
    """``edit(obj)`` changes the parsed JSON in place; the file is rewritten (NaN as NaN)."""
    path = Path(path)
    obj = json.loads(path.read_text())
    edit(obj)
    replace_bytes(path, json.dumps(obj).encode())


def table(root: Path, name: str) -> Path:
    return Path(root) / VERSION / f"{name}.json"


# --- the dataset's facts the cases refer to --------------------------------------------------------
@dataclass
class Facts:
    """Tokens and files of the session dataset, looked up once."""

    train: list  # sample tokens of split train, in order
    val: list
    files: dict  # (sample token, channel) -> filename relative to the data root
    pose_of: dict  # (sample token, channel) -> ego_pose token
    calib_of: dict  # channel -> calibrated_sensor token
    location: str  # location of the first scene
    locations: list = field(default_factory=list)


def dataset_facts(root: Path) -> Facts:
    from laptnet_cli.nuscenes import NuScenesDataset

    ds = NuScenesDataset(root, VERSION, use_cache=False)
    files, pose_of, calib_of = {}, {}, {}
    for s in ds.samples():
        for channel, token in s.data.items():
            rec = ds._sample_data[token]
            files[(s.token, channel)] = rec["filename"]
            pose_of[(s.token, channel)] = rec["ego_pose_token"]
            calib_of.setdefault(channel, rec["calibrated_sensor_token"])
    return Facts([s.token for s in ds.samples(["train"])], [s.token for s in ds.samples(["val"])], files, pose_of,
                 calib_of, ds.scenes[0].location, ds.locations)


# --- commands -----------------------------------------------------------------------------------
@dataclass
class Ctx:
    """Where one case runs: the (damaged) data root, the stage folders it reads, its output folder."""

    root: Path
    gt: Path
    depth: Path
    run: Path  # a training run folder (best.pt, last.pt)
    out: Path
    facts: Facts
    version: str = VERSION

    @property
    def checkpoint(self) -> Path:
        return self.run / "best.pt"


def command(ctx: Ctx, name: str) -> list:
    """The argv of one command against ``ctx`` (small settings: the session's grid and images)."""
    data = ["--dataroot", str(ctx.root), "--version", ctx.version]
    stages = ["--gt", str(ctx.gt), "--depth", str(ctx.depth)]
    return {
        "info": ["info", *data],
        "gen-gt": ["gen-gt", *data, "--out", str(ctx.out / "gt"), *GRID, "--workers", "1"],
        "precompute-depth": ["precompute-depth", *data, "--out", str(ctx.out / "depth"), "--final-dim", "64", "176",
                             "--downsample", "16", "--downsample", "8", "--workers", "1"],
        "coverage": ["coverage", *data, *stages, "--out", str(ctx.out / "coverage")],
        "train": ["train", *data, *stages, "--out", str(ctx.out / "run"), *TINY, "--steps", "2", "--val-every", "2",
                  "--batch-size", "4", "--workers", "0", "--precision", "fp32"],
        "eval": ["eval", "--checkpoint", str(ctx.checkpoint), *data, *stages, "--report", str(ctx.out / "report.json"),
                 "--save-predictions", str(ctx.out / "pred"), "--workers", "0", "--precision", "fp32"],
        "viz": ["viz", *data, *stages, "--checkpoint", str(ctx.checkpoint), "--sample", ctx.facts.val[0],
                "--sample", ctx.facts.train[0], "--out", str(ctx.out / "pictures"), "--device", "cpu"],
    }[name]


#: What would pass for finished output of each command (none may exist after a refusal).
def finished_outputs(ctx: Ctx, name: str) -> list:
    return {
        "info": [],
        "gen-gt": [ctx.out / "gt" / "manifest.json"],
        "precompute-depth": [ctx.out / "depth" / "manifest.json"],
        "coverage": [ctx.out / "coverage" / "manifest.json"],
        "train": [ctx.out / "run" / "last.pt", ctx.out / "run" / "best.pt", ctx.out / "run" / "metrics.jsonl"],
        "eval": [ctx.out / "report.json", ctx.out / "pred" / "manifest.json"],
        "viz": [ctx.out / "pictures"],  # no pictures at all: not a partial set
    }[name]


#: Every command that reads the dataset's tables.
DATA_COMMANDS = ("info", "gen-gt", "precompute-depth", "coverage", "train", "eval", "viz")


@dataclass
class Outcome:
    code: int
    out: str
    err: str
    crashed: BaseException | None = None

    @property
    def error_lines(self) -> list:
        return [line for line in self.err.splitlines() if line.startswith("error:")]


def run_cli(argv: list, capsys) -> Outcome:
    """``laptnet_cli.cli.main(argv)`` in this process: its exit status and what it printed. An
    exception other than SystemExit escaping main is a crash (what a user sees as a traceback)."""
    from laptnet_cli.cli import main

    capsys.readouterr()
    code, crashed = 0, None
    try:
        main([str(a) for a in argv])
    except SystemExit as exc:
        code = exc.code if isinstance(exc.code, int) else 1
    except BaseException as exc:  # noqa: BLE001 - a crash is what the test reports
        code, crashed = -1, exc
    captured = capsys.readouterr()
    return Outcome(code, captured.out, captured.err, crashed)


def assert_refused(outcome: Outcome, pattern: str, leftovers=()) -> str:
    """The command refused as the contract says (spec §8): exit 2, no traceback, the last line
    ``error: ...`` alone on one line and matching ``pattern`` (which names the file or option and
    the reason), and none of ``leftovers`` (finished-looking outputs) exists. Returns the line."""
    assert outcome.crashed is None, f"crashed with {type(outcome.crashed).__name__}: {outcome.crashed}"
    assert outcome.code == 2, f"exit {outcome.code}; stderr: {outcome.err[-2000:]}"
    text = outcome.out + outcome.err
    assert "Traceback" not in text, text[-3000:]
    lines = [line for line in outcome.err.splitlines() if line.strip()]
    assert lines and lines[-1].startswith("error: "), outcome.err[-2000:]
    assert len(outcome.error_lines) == 1, outcome.err[-2000:]
    assert re.search(pattern, lines[-1]), f"{lines[-1]!r} does not match {pattern!r}"
    for path in leftovers:
        assert not Path(path).exists(), f"{path} exists after a refusal"
    return lines[-1]
