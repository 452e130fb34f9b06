"""Relative paths in a --config TOML are relative to the TOML file's folder (the mmdet3d / Hydra
convention), not to the folder the command runs in; an error about such a path names the file and key;
absolute paths and ~ stay as written; a non-path value is never touched."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from laptnet_cli.cli import main


@pytest.fixture()
def elsewhere(tmp_path, monkeypatch):
    """The command runs in a folder that is not the config file's."""
    cwd = tmp_path / "elsewhere"
    cwd.mkdir()
    monkeypatch.chdir(cwd)
    from laptnet_cli import experiment

    monkeypatch.setattr(experiment, "FROM_FILE", {})
    return cwd


def _printed(capsys, *args) -> dict:
    capsys.readouterr()
    main(list(args))
    values = {}
    for line in capsys.readouterr().out.splitlines():
        if "=" in line and not line.startswith("#"):
            key, value = line.split("=", 1)
            values[key.strip()] = value.split("  #")[0].strip()
    return values


def test_relative_paths_are_relative_to_the_file(synth_root, tmp_path, elsewhere, capsys):
    folder = tmp_path / "configs" / "exp1"
    folder.mkdir(parents=True)
    rel = os.path.relpath(synth_root, folder)
    toml = folder / "exp.toml"
    toml.write_text(f'dataroot = "{rel}"\nversion = "v1.0-synth"\ngt = "out/gt"\n'
                    '[eval]\ncheckpoint = ["runs/a/best.pt", "/abs/b.pt"]\nreport = "~/r.json"\n'
                    'condition = ["night"]\n'
                    '[train]\nout = "runs/a"\n')
    given = os.path.relpath(toml, elsewhere)  # the file named relatively, from another folder
    folder_seen = Path(given).parent
    values = _printed(capsys, "--config", given, "--print-config", "eval")
    assert values["dataroot"] == f'"{folder_seen / rel}"'
    assert Path(values["dataroot"].strip('"')).resolve() == Path(synth_root).resolve()
    assert values["gt"] == f'"{folder_seen / "out/gt"}"'
    assert values["checkpoint"] == f'["{folder_seen / "runs/a/best.pt"}", "/abs/b.pt"]'
    assert values["report"] == f'"{Path("~/r.json").expanduser()}"'
    assert values["condition"] == '["night"]'  # not a path: as written
    assert _printed(capsys, "--config", given, "--print-config", "train")["out"] == f'"{folder_seen / "runs/a"}"'
    # and the command reads the dataset there, although the current folder holds nothing
    capsys.readouterr()
    main(["--config", given, "info", "--no-check-files"])
    assert "scenes" in capsys.readouterr().out


def test_a_message_about_such_a_path_names_the_file(tmp_path, elsewhere, capsys):
    folder = tmp_path / "cfg"
    folder.mkdir()
    (folder / "exp.toml").write_text('dataroot = "missing-data"\nversion = "v1.0-synth"\n')
    with pytest.raises(SystemExit) as exc:
        main(["--config", str(folder / "exp.toml"), "info"])
    err = capsys.readouterr().err
    assert exc.value.code == 2 and len(err.strip().splitlines()) == 1
    assert str(folder / "missing-data") in err
    assert f'({folder / "exp.toml"}: dataroot = "missing-data", relative to the file\'s folder)' in err


def test_path_note_matches_whole_paths_only(elsewhere, tmp_path):
    from laptnet_cli.experiment import file_relative, path_note

    assert file_relative("data", tmp_path / "exp.toml", "dataroot") == str(tmp_path / "data")
    assert path_note(f"{tmp_path / 'data'}: no such dataset folder").startswith(" (")
    assert path_note(f"{tmp_path / 'data'}/v1.0-x/scene.json: missing").startswith(" (")  # a file under it
    assert path_note(f"{tmp_path / 'data2'}: no such dataset folder") == ""
    assert path_note("--dataroot: data is wrong") == ""


def test_train_config_file_pretrained_is_relative_to_it(tmp_path, elsewhere):
    from laptnet_cli.train.config import read_config_file

    (tmp_path / "train.toml").write_text('pretrained = "weights/r18.pth"\nlr = 0.01\n')
    values = read_config_file(tmp_path / "train.toml")
    assert values == {"pretrained": str(tmp_path / "weights/r18.pth"), "lr": 0.01}
