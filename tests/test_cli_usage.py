"""Usage errors as a user sees them: the installed ``laptnet`` script, whatever typer it runs on.

Recent typer vendors click (``typer._click``) and no longer installs it; an import of ``click``
then crashed every usage error with a traceback. These run the real console entry point in a
subprocess, so they see the packages actually installed in this environment.
"""

from __future__ import annotations

import subprocess
import sys

import pytest

CASES = [
    (["no-such-command"], "no-such-command"),
    (["info", "--bogus"], "--bogus"),
    (["gen-gt", "--dataroot", "/tmp", "--bogus"], "--bogus"),
    (["gen-gt", "--dataroot"], "--dataroot"),  # option without its value
    (["gen-gt", "--version", "v1.0-mini", "--out", "x"], "--dataroot"),  # missing required option
    (["precompute-depth", "--dataroot", "/tmp", "--out", "x", "--downsample", "abc"], "--downsample"),
    (["synth", "--out", "x", "--scenes", "two"], "--scenes"),
]


def _laptnet(args):
    code = "import sys; from laptnet_cli.cli import main; sys.argv[0] = 'laptnet'; main()"
    return subprocess.run([sys.executable, "-c", code, *args], capture_output=True, text=True, timeout=60)


@pytest.mark.parametrize("args, names", CASES, ids=[" ".join(a) for a, _ in CASES])
def test_usage_errors_are_a_short_message_and_exit_2(args, names):
    result = _laptnet(args)
    assert result.returncode == 2, result.stderr
    assert "Traceback" not in result.stderr
    assert "Error" in result.stderr and names in result.stderr
    assert len(result.stderr.strip().splitlines()) <= 12  # a usage box, not a stack
    assert result.stdout == ""


def test_help_and_version_exit_0():
    result = _laptnet(["--help"])
    assert result.returncode == 0 and "gen-gt" in result.stdout
    result = _laptnet(["--version"])
    assert result.returncode == 0 and result.stdout.startswith("laptnet ")


def test_every_imported_distribution_is_declared():
    """Each third-party top-level module that laptnet_cli imports comes from a declared dependency."""
    import ast
    tomllib = pytest.importorskip("tomllib")  # Python 3.11+
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    declared = tomllib.loads((root / "pyproject.toml").read_text())["project"]["dependencies"]
    names = {d.split(";")[0].split("[")[0].split("<")[0].split(">")[0].split("=")[0].strip().lower() for d in declared}
    module_of = {"opencv-python-headless": "cv2"}
    modules = {module_of.get(n, n.replace("-", "_")) for n in names}
    imported = set()
    for path in (root / "laptnet_cli").rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                imported |= {a.name.split(".")[0] for a in node.names}
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                imported.add(node.module.split(".")[0])
    third_party = {m for m in imported if m not in sys.stdlib_module_names and m != "laptnet_cli"}
    # click only as typer's own fallback for typer versions that depend on it (cli._click_exceptions)
    assert third_party - {"click"} <= modules, f"undeclared: {sorted(third_party - modules - {'click'})}"
