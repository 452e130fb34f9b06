"""Docs that must not drift: the shipped copy of the contract and the CI command of README.md."""

from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def test_shipped_spec_copy_matches_the_contract():
    contract = ROOT.parent / "shared" / "spec.md"
    if not contract.exists():
        pytest.skip("the project workspace's shared/spec.md is not beside this checkout")
    copy = (ROOT / "docs" / "spec.md").read_text()
    body = copy.split("-->\n\n", 1)[1]
    assert body == contract.read_text(), "docs/spec.md is stale: copy shared/spec.md into it again"


def test_ci_runs_the_test_command_of_the_readme():
    readme = (ROOT / "README.md").read_text()
    ci = (ROOT / ".ci" / "run").read_text()
    command = next(line for line in ci.splitlines() if "pytest" in line)
    assert command.strip() in readme


def test_ci_runs_both_readme_commands_in_fresh_virtual_environments():
    import subprocess
    import sys

    ci = (ROOT / ".ci" / "run").read_text()
    blocks = [
        subprocess.run([sys.executable, str(ROOT / ".ci" / "readme_block.py"), str(n)], capture_output=True,
                       text=True, check=True).stdout.strip()
        for n in (1, 2)
    ]
    assert "laptnet" in blocks[0] and "pytest" in blocks[1]
    assert blocks[1] in ci  # the test command, verbatim
    assert "readme_block.py 1" in ci  # the demo command, read from README at run time
    assert ci.count("python3 -m venv") == 1 and ci.count("fresh_venv ") == 2
