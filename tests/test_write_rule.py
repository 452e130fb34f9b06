"""The write rule of spec §8, as a matrix: every writing command x every kind of folder it may be
pointed at. A command writes only into a new or empty folder or one of its own kind; ``--overwrite``
replaces only its own kind; an output that is, holds or lies inside an input is refused. Every
refused case must leave every file byte for byte as it was (sha256 before and after) and create
nothing, and exit 2 with a one-line message naming the folder."""

from __future__ import annotations

import hashlib
import os
import shutil
from pathlib import Path

import pytest

from laptnet_cli.cli import main
from stage_args import refused

GRID = ["--xbound", "-32", "32", "1", "--ybound", "-32", "32", "1"]
TINY = ["--encoder", "resnet18", "--encoder-width", "8", "--channels", "16", "--decoder-width", "8", "--steps", "1",
        "--workers", "0"]


def _snapshot(*roots) -> dict:
    """Every file's sha256 and every folder under ``roots`` (a root that does not exist counts too)."""
    seen = {}
    for root in roots:
        root = Path(root)
        seen[str(root)] = "exists" if root.exists() else "absent"
        for dirpath, dirnames, filenames in os.walk(root):
            for name in dirnames:
                seen[os.path.join(dirpath, name)] = "dir"
            for name in filenames:
                path = os.path.join(dirpath, name)
                with open(path, "rb") as f:
                    seen[path] = hashlib.sha256(f.read()).hexdigest()
    return seen


def _dataroot_stamp(root: Path) -> dict:
    """The session dataset's files by size and mtime (74 MB: hashed only where it is the target)."""
    out = {}
    for dirpath, dirnames, filenames in os.walk(root):
        out[dirpath] = sorted(dirnames + filenames)
        for name in filenames:
            st = os.stat(os.path.join(dirpath, name))
            out[os.path.join(dirpath, name)] = (st.st_size, st.st_mtime_ns)
    return out


@pytest.fixture(scope="module")
def zoo(train_inputs, trained_run, tmp_path_factory):
    """One folder of each kind a user may point a command at, plus the inputs the commands read."""
    base = tmp_path_factory.mktemp("zoo")
    root = train_inputs["root"]
    z = {"root": root, "base": base}
    shutil.copytree(train_inputs["gt"], base / "gt")
    shutil.copytree(train_inputs["depth"], base / "depth")
    shutil.copytree(trained_run, base / "run")
    z["gt"], z["depth"], z["run"] = base / "gt", base / "depth", base / "run"
    common = ["--dataroot", str(root), "--version", "v1.0-synth"]
    with _NoExit():
        main(["coverage", *common, "--depth", str(z["depth"]), "--gt", str(z["gt"]), "--out", str(base / "coverage")])
        main(["eval", "--checkpoint", str(z["run"] / "best.pt"), *common, "--gt", str(z["gt"]), "--depth",
              str(z["depth"]), "--save-predictions", str(base / "pred"), "--workers", "0"])
    z["coverage"], z["pred"] = base / "coverage", base / "pred"
    user = base / "user"
    (user / "sub").mkdir(parents=True)
    (user / "notes.txt").write_text("my notes\n")
    (user / "last.pt").write_bytes(b"my own checkpoint")
    (user / "sub" / "data.csv").write_text("a,b\n1,2\n")
    z["user"] = user
    home = base / "home"
    (home / ".ssh").mkdir(parents=True)
    (home / ".bashrc").write_text("export A=1\n")
    (home / ".profile").write_text("# profile\n")
    (home / ".ssh" / "known_hosts").write_text("host key\n")
    z["home"] = home
    dataset = base / "dataset"  # a nuScenes-format dataset laptnet did not write (its tables and a map)
    shutil.copytree(root / "v1.0-synth", dataset / "v1.0-synth")
    shutil.copytree(root / "maps", dataset / "maps")
    z["dataset"] = dataset
    (base / "file.txt").write_text("a file, not a folder\n")
    z["file"] = base / "file.txt"
    return z


class _NoExit:
    """Stage commands called through main() return normally; a SystemExit here is a broken fixture."""

    def __enter__(self):
        return self

    def __exit__(self, kind, value, tb):
        if kind is SystemExit:
            raise AssertionError(f"fixture command exited with {value.code}")
        return False


def _command(name: str, z: dict, out: Path, overwrite: bool) -> list:
    common = ["--dataroot", str(z["root"]), "--version", "v1.0-synth"]
    inputs = ["--gt", str(z["gt"]), "--depth", str(z["depth"])]
    flag = ["--overwrite"] if overwrite else []
    return {
        "gen-gt": ["gen-gt", *common, "--out", str(out), *GRID, "--workers", "1", *flag],
        "precompute-depth": ["precompute-depth", *common, "--out", str(out), "--final-dim", "64", "176",
                             "--workers", "1", *flag],
        "coverage": ["coverage", *common, *inputs, "--out", str(out), *flag],
        "train": ["train", *common, *inputs, "--out", str(out), *TINY, *flag],
        "eval": ["eval", "--checkpoint", str(z["run"] / "best.pt"), *common, *inputs, "--save-predictions",
                 str(out), "--workers", "0", *flag],
        "viz": ["viz", *common, "--gt", str(z["gt"]), "--sample", _first_token(z), "--out", str(out)],
        "viz-run": ["viz", "--run", str(z["run"]), "--out", str(out)],
        "synth": ["synth", "--out", str(out), "--scenes", "1", "--samples-per-scene", "1", "--image-size", "160x90",
                  "--workers", "1", *flag],
        "demo": ["demo", "--out", str(out), "--quick"],
    }[name]


def _first_token(z: dict) -> str:
    from laptnet_cli.gt.format import GroundTruth

    return GroundTruth.open(z["gt"]).tokens[0]


#: The kind each command writes: pointed at a folder of that kind it may go on (not part of the matrix).
OWN = {"gen-gt": "gt", "precompute-depth": "depth", "coverage": "coverage", "train": "run", "eval": "pred"}
HAS_OVERWRITE = {"gen-gt", "precompute-depth", "coverage", "train", "eval", "synth"}
TARGETS = ["user", "home", "gt", "depth", "coverage", "pred", "run", "dataset", "file"]
CASES = [(cmd, target, ow) for cmd in ["gen-gt", "precompute-depth", "coverage", "train", "eval", "viz", "viz-run",
                                        "synth", "demo"]
         for target in TARGETS if OWN.get(cmd) != target
         for ow in ([False, True] if cmd in HAS_OVERWRITE else [False])]


@pytest.mark.parametrize("cmd, target, overwrite", CASES,
                         ids=[f"{c}-{t}{'-overwrite' if o else ''}" for c, t, o in CASES])
def test_refused_and_nothing_touched(zoo, cmd, target, overwrite, capsys):
    out = zoo[target]
    before, stamp = _snapshot(zoo["base"]), _dataroot_stamp(zoo["root"])
    err = refused(_command(cmd, zoo, out, overwrite), capsys)
    assert str(out) in err
    assert _snapshot(zoo["base"]) == before
    assert _dataroot_stamp(zoo["root"]) == stamp


#: (command, the option of one of its inputs, how --out relates to it).
INPUT_CASES = [
    ("gen-gt", "root", "is"), ("gen-gt", "root", "inside"), ("precompute-depth", "root", "inside"),
    ("coverage", "depth", "is"), ("coverage", "gt", "inside"), ("coverage", "root", "inside"),
    ("train", "gt", "is"), ("train", "depth", "inside"), ("train", "root", "inside"),
    ("eval", "gt", "is"), ("eval", "depth", "inside"), ("eval", "run", "inside"), ("eval", "root", "inside"),
    ("viz", "gt", "inside"), ("viz", "root", "inside"), ("viz-run", "run", "inside"),
]


@pytest.mark.parametrize("cmd, source, relation", INPUT_CASES, ids=[f"{c}-{s}-{r}" for c, s, r in INPUT_CASES])
def test_output_in_its_own_inputs_isrefused(zoo, cmd, source, relation, capsys):
    folder = zoo[source]
    out = folder if relation == "is" else folder / "new-output"
    full = source == "root"  # hash the 74 MB dataset only where it is the target
    before = _snapshot(zoo["base"], *([folder] if full else []))
    stamp = _dataroot_stamp(zoo["root"])
    for overwrite in ([False, True] if cmd in HAS_OVERWRITE else [False]):
        err = refused(_command(cmd, zoo, out, overwrite), capsys)
        assert "an input of this command" in err, err
    assert not (folder / "new-output").exists()
    assert _snapshot(zoo["base"], *([folder] if full else [])) == before
    assert _dataroot_stamp(zoo["root"]) == stamp


def test_output_holding_an_input_isrefused(zoo, capsys):
    """--out a folder that holds the GT it reads (the base folder holds user files too: the input
    check comes first, so the message names the input)."""
    before = _snapshot(zoo["base"])
    for cmd in ("train", "coverage", "eval"):
        err = refused(_command(cmd, zoo, zoo["base"], True), capsys)
        assert "holds --gt" in err or "holds --depth" in err or "holds the run folder" in err, err
    assert _snapshot(zoo["base"]) == before


def test_report_and_csv_files(zoo, tmp_path, capsys):
    """--report/--csv replace only a report/CSV eval wrote, never a user's file or an input's file,
    and a missing parent folder is made (checked before the evaluation, not after it)."""
    common = ["eval", "--checkpoint", str(zoo["run"] / "best.pt"), "--dataroot", str(zoo["root"]), "--version",
              "v1.0-synth", "--gt", str(zoo["gt"]), "--depth", str(zoo["depth"]), "--workers", "0"]
    before = _snapshot(zoo["base"])
    for option, target in (("--report", zoo["user"] / "notes.txt"), ("--csv", zoo["user"] / "sub" / "data.csv"),
                           ("--report", zoo["gt"] / "manifest.json"), ("--report", zoo["gt"] / "r.json"),
                           ("--csv", zoo["run"] / "metrics.jsonl"), ("--report", zoo["user"])):
        err = refused([*common, option, str(target)], capsys)
        assert str(target) in err
    assert _snapshot(zoo["base"]) == before
    report, csv = tmp_path / "new" / "sub" / "r.json", tmp_path / "r.csv"
    main([*common, "--report", str(report), "--csv", str(csv)])
    assert report.is_file() and csv.is_file()
    main([*common, "--report", str(report), "--csv", str(csv)])  # its own files: replaced


def _files(folder: Path) -> dict:
    """{relative path: (mtime_ns, sha256)} of every file under ``folder`` (the lock and state files aside)."""
    return {str(p.relative_to(folder)): (p.stat().st_mtime_ns, hashlib.sha256(p.read_bytes()).hexdigest())
            for p in sorted(folder.rglob("*")) if p.is_file() and ".laptnet" not in p.parts}


def _assert_written_again(before: dict, folder: Path, main_file: str) -> None:
    """The second run wrote ``main_file`` anew (a later mtime), and the same files with the same bytes
    (every command here is deterministic), no file left over from the first run."""
    after = _files(folder)
    assert after.keys() == before.keys() and main_file in after
    assert after[main_file][0] > before[main_file][0], f"{main_file} was not written again"
    assert {k: v[1] for k, v in after.items()} == {k: v[1] for k, v in before.items()}


def test_own_kind_and_empty_folders_are_written(zoo, tmp_path, capsys):
    """The allowed cells: a new folder, an empty folder, and --overwrite of the command's own kind, each
    written (again) in full."""
    empty = tmp_path / "empty"
    empty.mkdir()
    main(_command("gen-gt", zoo, empty, False))
    assert (empty / "manifest.json").exists() and list(empty.glob("part-*"))
    before = _files(empty)
    main(_command("gen-gt", zoo, empty, True))  # its own kind, replaced
    _assert_written_again(before, empty, "manifest.json")
    synth = tmp_path / "synth"
    main(_command("synth", zoo, synth, False))
    assert (synth / ".laptnet" / "kind.json").exists()
    err = refused(_command("synth", zoo, synth, False), capsys)  # its own kind, but no --overwrite
    assert "--overwrite" in err
    before = _files(synth)
    main(_command("synth", zoo, synth, True))
    _assert_written_again(before, synth, "v1.0-synth/scene.json")
    pred = tmp_path / "pred"
    main(_command("eval", zoo, pred, False))
    err = refused(_command("eval", zoo, pred, False), capsys)  # earlier predictions: only with --overwrite
    assert "--overwrite" in err
    before = _files(pred)
    main(_command("eval", zoo, pred, True))
    _assert_written_again(before, pred, "manifest.json")
    pictures = tmp_path / "pictures"
    main(_command("viz", zoo, pictures, False))
    before = _files(pictures)
    assert any(name.endswith(".png") for name in before)
    main(_command("viz", zoo, pictures, False))  # its own pictures, drawn again
    _assert_written_again(before, pictures, next(name for name in before if name.endswith(".png")))


def test_refusal_messages(zoo, capsys):
    """The lines a user reads (quoted in the issue note)."""
    err = refused(_command("eval", zoo, zoo["gt"], False), capsys)
    assert "is --gt" in err and "an input of this command" in err
    err = refused(_command("synth", zoo, zoo["user"], True), capsys)
    assert "3 files that no laptnet command wrote (last.pt, notes.txt, sub/)" in err
    err = refused(_command("train", zoo, zoo["user"], False), capsys)
    assert "3 files that no laptnet command wrote" in err and "train writes only" in err
    err = refused(_command("gen-gt", zoo, zoo["depth"], True), capsys)
    assert "a laptnet-depth folder (precompute-depth output)" in err and "laptnet-gt" in err
    err = refused(_command("synth", zoo, zoo["dataset"], True), capsys)
    assert "a nuScenes-format dataset (v1.0-synth)" in err
