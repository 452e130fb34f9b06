"""tests/oracles.py: a test whose oracle package does not import is skipped, except under CI, where it fails."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from oracles import PACKAGES, in_ci, require


@pytest.mark.parametrize("value, ci", [("true", True), ("1", True), ("yes", True), ("", False), ("false", False),
                                       ("0", False), (None, False)])
def test_ci_is_any_value_but_empty_0_false_or_no(monkeypatch, value, ci):
    if value is None:
        monkeypatch.delenv("CI", raising=False)
    else:
        monkeypatch.setenv("CI", value)
    assert in_ci() is ci


def test_a_missing_oracle_skips_outside_ci_and_fails_under_it(monkeypatch):
    monkeypatch.delenv("CI", raising=False)
    with pytest.raises(pytest.skip.Exception, match="no_such_oracle"):
        require("no_such_oracle.sub")
    monkeypatch.setenv("CI", "true")
    with pytest.raises(pytest.fail.Exception, match="CI is set"):
        require("no_such_oracle.sub")
    assert require("json").dumps([1]) == "[1]"  # one that imports is returned


def test_a_whole_oracle_module_fails_under_ci_when_the_devkit_is_hidden(tmp_path):
    """pytest on test_reader_oracle.py (module-level ``require``) with a ``nuscenes`` that does not import
    and CI=true: a collection error, not a skip. (No conftest: it would import torch, seconds on a busy machine.)"""
    (tmp_path / "nuscenes").mkdir()
    (tmp_path / "nuscenes" / "__init__.py").write_text("raise ImportError('hidden by the test')\n")
    tests = Path(__file__).parent
    env = dict(os.environ, CI="true", PYTHONPATH=os.pathsep.join([str(tmp_path), str(tests)]))
    run = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "--noconftest", "-o",
                          "addopts=", str(tests / "test_reader_oracle.py")], capture_output=True, text=True, env=env,
                         cwd=tmp_path, timeout=120)
    assert run.returncode == 2 and "1 error" in run.stdout and "CI is set" in run.stdout, run.stdout[-2000:]


def test_every_oracle_of_the_suite_is_named():
    assert set(PACKAGES) == {"nuscenes", "efficientnet_pytorch", "onnxruntime", "torchvision"}
