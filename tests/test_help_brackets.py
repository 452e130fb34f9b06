"""Help texts print their brackets: typer renders help with rich markup, which takes ``[train]`` for a
style tag and drops it (``laptnet --help`` once read "a  /  /  ... table"). Every help text of every
command and option is scanned as click holds it, and rich's own markup parser says what would print."""

from __future__ import annotations

import os
import re
import subprocess
import sys

import typer
from rich.text import Text

from laptnet_cli.cli import _shown_whole, app


def _help_texts():
    """``(where, text)`` of the group, every command and every option's help."""
    root = typer.main.get_command(app)
    yield "laptnet", root.help or ""
    for param in root.params:
        yield f"laptnet {param.name}", getattr(param, "help", "") or ""
    for name, command in root.commands.items():
        yield f"laptnet {name}", command.help or ""
        for param in command.params:
            yield f"laptnet {name} {param.name}", getattr(param, "help", "") or ""


def test_no_help_text_loses_a_bracket_to_rich_markup():
    checked = 0
    for where, text in _help_texts():
        printed = Text.from_markup(text).plain
        meant = text.replace("\\[", "[")  # an escaped bracket prints as a bracket
        assert printed == meant, f"{where}: rich prints {printed!r} for {meant!r}"
        checked += "[" in meant
    assert checked >= 1  # the --config help names its [train] / [eval] tables


def test_shown_whole_escapes_only_what_rich_would_eat():
    for text in ("a [train] / [eval] table", "[bold]x[/] y", "[default: 4]"):
        assert Text.from_markup(_shown_whole(text)).plain == text
    for text in ("no brackets", "a list [1, 2]", "x[0]"):  # rich leaves these alone: nothing to escape
        assert _shown_whole(text) == text
    assert re.search(r"\\\[train]", _shown_whole("a [train] table"))


def test_root_help_prints_the_table_names():
    code = "import sys; from laptnet_cli.cli import main; sys.argv[0] = 'laptnet'; main()"
    env = {**os.environ, "COLUMNS": "200", "NO_COLOR": "1", "TERM": "dumb"}
    result = subprocess.run([sys.executable, "-c", code, "--help"], capture_output=True, text=True, timeout=120,
                            env=env, stdin=subprocess.DEVNULL)
    assert result.returncode == 0, result.stderr
    assert "a [train] / [eval] / [gen-gt] ... table" in " ".join(result.stdout.replace("│", " ").split())
