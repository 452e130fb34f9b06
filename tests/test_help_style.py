"""``laptnet CMD --help`` in one style for every command, as a user sees it (the installed entry point,
COLUMNS=100, NO_COLOR, stdout not a terminal): flags without a value placeholder, choice options
listing their words, tuples naming their parts, one way of stating defaults; and one spelling of
each option shared between stages (``--classes``, ``--split``), the old one still parsing."""

from __future__ import annotations

import os
import re
import subprocess
import sys

import pytest

COMMANDS = ["info", "gen-gt", "precompute-depth", "train", "eval", "score", "viz", "coverage", "verify", "demo",
            "export", "synth"]


def _laptnet(args, columns=100):
    code = "import sys; from laptnet_cli.cli import main; sys.argv[0] = 'laptnet'; main()"
    env = {**os.environ, "COLUMNS": str(columns), "NO_COLOR": "1", "TERM": "dumb"}
    return subprocess.run([sys.executable, "-c", code, *args], capture_output=True, text=True, timeout=120, env=env,
                          stdin=subprocess.DEVNULL)


@pytest.fixture(scope="module")
def helps():
    texts = {}
    for command in ["", *COMMANDS]:
        result = _laptnet([command, "--help"] if command else ["--help"])
        assert result.returncode == 0 and result.stderr == "", result.stderr
        texts[command] = result.stdout
    return texts


def _option_line(text: str, flag: str) -> str:
    """The first line of ``flag``'s row in a help table."""
    for line in text.splitlines():
        if re.search(rf"(^|\s){re.escape(flag)}(\s|$)", line.strip("│ ")):
            return line
    raise AssertionError(f"{flag} not in the help:\n{text}")


def test_no_type_placeholders_and_no_bool_metavar(helps):
    for command, text in helps.items():
        for placeholder in ("<bool>", "<str>", "<int>", "<float>", "<list[", "float,float", "int,int", "TEXT...",
                            "\x1b["):
            assert placeholder not in text, f"laptnet {command} --help shows {placeholder!r}"
        assert max(len(line) for line in text.splitlines()) <= 100, command
        help_line = _option_line(text, "--help")
        assert re.search(r"--help\s+Show this message and exit\.", help_line), help_line


def test_flags_have_no_value_placeholder(helps):
    for command, flag in [("gen-gt", "--overwrite"), ("train", "--resume"), ("train", "--pretrained-partial"),
                          ("demo", "--quick"), ("", "--debug"), ("eval", "--overwrite")]:
        line = _option_line(helps[command], flag)
        after = line.split(flag, 1)[1].strip("│ ")
        assert re.match(r"[A-Z][a-z]", after), f"{command} {flag}: {line!r}"  # the help sentence comes next


def test_choice_options_list_their_words(helps):
    from laptnet_cli.conventions import RASTER_RULES
    from laptnet_cli.gt.format import SHARD_FORMATS
    from laptnet_cli.runtime import ON_ERROR
    from laptnet_cli.train.config import ENCODERS, PRECISIONS

    assert _option_line(helps["gen-gt"], "--format").split("--format")[1].split()[0] == \
        "[" + "|".join(SHARD_FORMATS) + "]"
    assert "[" + "|".join(RASTER_RULES) + "]" in _option_line(helps["gen-gt"], "--raster-rule")
    for command in ("precompute-depth", "coverage", "eval", "train"):
        assert "[stop|skip]" in _option_line(helps[command], "--on-error") and tuple(ON_ERROR) == ("stop", "skip")
    assert "[" + "|".join(PRECISIONS) + "]" in _option_line(helps["eval"], "--precision")
    assert "[auto|cpu|cuda|cuda:N]" in _option_line(helps["viz"], "--device")
    encoder = helps["train"].split("--encoder", 1)[1].split("--downsample")[0]
    assert all(name in encoder for name in ENCODERS)  # a long list: named in the sentence


def test_tuples_name_their_parts(helps):
    for command, flag, parts in [("gen-gt", "--xbound", "MIN MAX STEP"), ("gen-gt", "--ybound", "MIN MAX STEP"),
                                 ("train", "--zbound", "MIN MAX"), ("coverage", "--zbound", "MIN MAX"),
                                 ("precompute-depth", "--final-dim", "FH FW"),
                                 ("precompute-depth", "--crop", "X0 Y0 X1 Y1")]:
        assert f"{flag} " in _option_line(helps[command], flag) and parts in _option_line(helps[command], flag)


def test_verify_usage_names_its_argument(helps):
    assert "Usage: laptnet verify [OPTIONS] OUT" in helps["verify"]
    assert "{out}" not in helps["verify"].lower()


#: Options that, left out, mean "none" (an extra output, an optional input): no default to state.
UNSET = {("train", "--epochs"), ("train", "--pretrained"), ("train", "--config"), ("train", "--depth"),
         *((c, o) for c in ("eval", "score") for o in ("--distance-bands", "--report", "--csv", "--thresholds")),
         ("eval", "--save-predictions"), ("eval", "--depth"),
         *(("viz", o) for o in ("--dataroot", "--gt", "--depth", "--checkpoint", "--sample", "--scene", "--split",
                                "--condition", "--limit", "--run"))}


def test_one_default_style_in_every_command():
    """A default known in the signature is typer's ``[default: X]``; one resolved later (None there)
    says "Default: X." in its help; no other wording ("Default 4.", "(default: ...)")."""
    import typer.main

    from laptnet_cli.cli import app

    group = typer.main.get_command(app)
    for name, command in group.commands.items():
        for param in command.params:
            if param.param_type_name != "option" or param.hidden:
                continue
            text = param.help or ""
            where = f"laptnet {name} {param.opts[0]}"
            # "Default 4.", "(default: all)", "...; default 1 epoch" (a remark such as "the default is the
            # paper's" is no statement of the value)
            assert not re.search(r"\bDefault(?!: )|[(;,] ?default\b|\bdefault:", text), f"{where}: {text!r}"
            flag_off = getattr(param, "is_flag", False) and not param.secondary_opts and not param.default
            if param.default is None and not param.required and not flag_off and (name, param.opts[0]) not in UNSET:
                assert "Default: " in text, f"{where}: default resolved later but not stated: {text!r}"
            elif param.default is not None and not flag_off and param.show_default is not False:
                assert "Default: " not in text, f"{where}: default stated twice (typer shows it): {text!r}"


def test_classes_is_one_spelling_and_class_still_parses(helps):
    for command in ("gen-gt", "train"):
        assert "--classes " in _option_line(helps[command], "--classes")
        assert not re.search(r"--class(\s|,|$)", helps[command]), f"{command} still lists --class"
    for old in (["--class", "vehicle"], ["--class=vehicle"]):
        result = _laptnet(["train", "--dataroot", "/nonexistent-laptnet-root", "--gt", "/nonexistent-gt", "--depth",
                           "/nonexistent-depth", "--out", "/nonexistent-run", *old])
        assert result.returncode == 2 and "No such option" not in result.stderr, result.stderr
        assert result.stderr.startswith("error: "), result.stderr  # got past the parser, to the inputs
    result = _laptnet(["gen-gt", "--dataroot", "/nonexistent-laptnet-root", "--out", "/nonexistent-gt",
                       "--class", "vehicle"])
    assert result.returncode == 2 and "No such option" not in result.stderr


def test_split_takes_all_in_the_sharded_stages():
    from laptnet_cli.cli import _splits

    assert _splits(None) is None and _splits([]) is None and _splits(["all"]) is None
    assert _splits(["train", "val"]) == ["train", "val"] and _splits(["val"]) == ["val"]


def test_help_in_a_narrow_terminal_keeps_one_line_errors():
    result = _laptnet(["gen-gt", "--help"], columns=60)
    assert result.returncode == 0 and max(len(line) for line in result.stdout.splitlines()) <= 60


# --- one experiment file for every command (issue 23 item 13) ------------------------------------------
def test_an_experiment_file_feeds_every_command_and_flags_override_it(tmp_path, capsys):
    from laptnet_cli.cli import main

    exp = tmp_path / "exp.toml"
    exp.write_text('dataroot = "/data/ds"\nversion = "v9"\n\n[train]\nout = "runs/x"\ngt = "g"\nclass = ["vehicle"]\n'
                   'batch-size = 3\n\n[gen-gt]\nout = "gt_out"\n')
    main(["--config", str(exp), "--print-config", "train", "--batch-size", "5"])
    text = capsys.readouterr().out
    import tomllib

    table = tomllib.loads(text)["train"]  # the printout is a TOML table the file takes back
    assert table["dataroot"] == "/data/ds" and table["version"] == "v9" and table["out"] == str(tmp_path / "runs/x")
    assert table["classes"] == ["vehicle"] and table["batch_size"] == 5  # the flag over the file
    assert 'batch_size = 5  # flag' in text and f'out = "{tmp_path / "runs/x"}"  # file' in text
    assert "lr = 0.001  # default" in text
    main(["--config", str(exp), "--print-config", "gen-gt"])
    gen = tomllib.loads(capsys.readouterr().out)["gen-gt"]
    assert gen["out"] == str(tmp_path / "gt_out") and gen["dataroot"] == "/data/ds" and "batch_size" not in gen


@pytest.mark.parametrize("body,needle", [
    ('[train]\nbatchsize = 3\n', "[train] unknown key 'batchsize' (laptnet train has no option --batchsize)"),
    ('[trian]\nsteps = 3\n', "unknown table [trian]"),
    ('frobnicate = 1\n', "unknown key 'frobnicate'"),
    ('[train\n', "malformed TOML"),
])
def test_a_bad_experiment_file_is_a_one_line_error(tmp_path, capsys, body, needle):
    from laptnet_cli.cli import main

    exp = tmp_path / "exp.toml"
    exp.write_text(body)
    with pytest.raises(SystemExit) as exc:
        main(["--config", str(exp), "train", "--out", str(tmp_path / "r")])
    err = capsys.readouterr().err
    assert exc.value.code == 2 and needle in err and "Traceback" not in err and not (tmp_path / "r").exists()
