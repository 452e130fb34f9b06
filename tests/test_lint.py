"""The linter is part of the test suite (CI runs README's pytest command, so it runs ruff too).

Its configuration is ``[tool.ruff]`` in pyproject.toml; ruff itself comes with the ``test`` extra.
"""

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_ruff_finds_nothing():
    proc = subprocess.run([sys.executable, "-m", "ruff", "check", "--no-cache", "laptnet_cli", "tests", "bench"],
                          cwd=ROOT, capture_output=True, text=True, timeout=120)
    if "No module named ruff" in proc.stderr:
        raise AssertionError("ruff is not installed: pip install -e '.[test]' (see README)")
    assert proc.returncode == 0, proc.stdout + proc.stderr
