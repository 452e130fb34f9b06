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
    extras = tomllib.loads((root / "pyproject.toml").read_text())["project"]["optional-dependencies"]
    optional = [d for name, deps in extras.items() if name != "test" for d in deps]  # export, tensorboard

    def modules_of(requirements) -> set:
        names = {d.split(";")[0].split("[")[0].split("<")[0].split(">")[0].split("=")[0].strip().lower()
                 for d in requirements}
        module_of = {"opencv-python-headless": "cv2"}
        return {module_of.get(n, n.replace("-", "_")) for n in names}

    modules, optional_modules = modules_of(declared), modules_of(optional)
    imported, at_module_level = set(), set()
    for path in (root / "laptnet_cli").rglob("*.py"):
        tree = ast.parse(path.read_text())
        top = {id(node) for node in tree.body}
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                found = {a.name.split(".")[0] for a in node.names}
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                found = {node.module.split(".")[0]}
            else:
                continue
            imported |= found
            if id(node) in top:
                at_module_level |= found
    third_party = {m for m in imported if m not in sys.stdlib_module_names and m != "laptnet_cli"}
    # click only as typer's own fallback for typer versions that depend on it (cli._click_exceptions);
    # an optional extra's package only where a command needs it (imported inside a function, never at import).
    undeclared = third_party - modules - optional_modules - {"click"}
    assert not undeclared, f"undeclared: {sorted(undeclared)}"
    eager = (at_module_level & optional_modules) - modules
    assert not eager, f"optional packages imported at module level (every command would need them): {sorted(eager)}"
