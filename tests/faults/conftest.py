"""Fixtures of the fault-injection suite: the session's dataset, its stage outputs and trained run
(tests/conftest.py), a few variants of them made once, and damaged copies made per case."""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parent))  # faultkit, beside this file

from faultkit import GRID, VERSION, Ctx, copy_dataroot, dataset_facts  # noqa: E402


@pytest.fixture(scope="session")
def facts(synth_root):
    return dataset_facts(synth_root)


@pytest.fixture(scope="session")
def variants(synth_root, train_inputs, tmp_path_factory):
    """``variants(name)``: a stage folder made with other settings than the session's, made on
    first use: gt-train-only (--split train), gt-grid16 (another grid), gt-vehicle (one class),
    depth-48 (another image size)."""
    from laptnet_cli.cli import main

    base = tmp_path_factory.mktemp("variants")
    made = {}
    data = ["--dataroot", str(synth_root), "--version", VERSION, "--workers", "1"]
    recipes = {
        "gt-train-only": ["gen-gt", *data, *GRID, "--split", "train"],
        "gt-grid16": ["gen-gt", *data, "--xbound", "-16", "16", "1", "--ybound", "-16", "16", "1"],
        "gt-vehicle": ["gen-gt", *data, *GRID, "--classes", "vehicle"],
        "depth-48": ["precompute-depth", *data, "--final-dim", "48", "176", "--downsample", "16", "--downsample", "8"],
    }

    def get(name: str) -> Path:
        if name not in made:
            out = base / name
            main(recipes[name] + ["--out", str(out)])
            made[name] = out
        return made[name]

    return get


@pytest.fixture(scope="session")
def case_world(synth_root, train_inputs, trained_run, facts, variants, tmp_path_factory):
    """``case_world(name, damage)``: the Ctx of one case, damaged once and shared by the commands
    of that case (each test gets its own output folder)."""
    made = {}

    def get(name: str, damage) -> Ctx:
        if name not in made:
            base = tmp_path_factory.mktemp(f"case-{name}")
            ctx = Ctx(root=copy_dataroot(synth_root, base / "data"), gt=train_inputs["gt"], depth=train_inputs["depth"],
                      run=trained_run, out=base / "out", facts=facts)
            if damage is not None:
                damage(ctx, variants)
            made[name] = ctx
        return made[name]

    return get


@pytest.fixture
def ctx_for(case_world, tmp_path):
    """The case's Ctx with a fresh output folder for this test."""

    def get(name: str, damage) -> Ctx:
        ctx = dataclasses.replace(case_world(name, damage), out=tmp_path / "out")
        ctx.out.mkdir()
        return ctx

    return get
