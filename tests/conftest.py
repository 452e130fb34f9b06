"""Shared fixtures: one small synthetic nuScenes-format dataset for the whole test session."""

from __future__ import annotations

import pytest
import torch

# One intra-op thread: the tests' models are tiny, and on a 2-core machine shared with other work
# OpenMP threads that spin against each other made a training step 50x slower (measured).
torch.set_num_threads(1)

#: The options of the session dataset: 3 scenes (day / night / rain) x 4 samples, small images
#: (rendered at full internal resolution so the renderer's id buffer is pixel-exact), splits
#: train / val / train. Tests that rebuild the world behind the files use these.
SYNTH_PARAMS = dict(
    version="v1.0-synth",
    seed=0,
    scenes=3,
    samples_per_scene=4,
    image_size=(400, 225),
    conditions=("day", "night", "rain"),
    workers=1,
    progress=False,
)


@pytest.fixture(scope="session")
def synth_params() -> dict:
    """A copy of the options that ``synth_root`` was generated with."""
    return dict(SYNTH_PARAMS)


@pytest.fixture(scope="session")
def synth_root(tmp_path_factory):
    """DATAROOT of the session's synthetic dataset (version 'v1.0-synth'); generated once."""
    from laptnet_cli.synth import generate_dataset

    root = tmp_path_factory.mktemp("synth") / "dataroot"
    generate_dataset(root, **SYNTH_PARAMS)
    return root


@pytest.fixture(scope="session")
def train_inputs(synth_root, tmp_path_factory):
    """gen-gt (64 x 64 cells of 1 m) and precompute-depth (64 x 176 images, factors 16 and 8) of the
    session dataset, made by the real commands: the inputs of the train/eval/coverage/viz tests."""
    from pathlib import Path

    from laptnet_cli.cli import main

    out = tmp_path_factory.mktemp("train_inputs")
    grid = ["--xbound", "-32", "32", "1", "--ybound", "-32", "32", "1"]
    main(["gen-gt", "--dataroot", str(synth_root), "--version", "v1.0-synth", "--out", str(out / "gt"), *grid,
          "--workers", "1"])
    main(["precompute-depth", "--dataroot", str(synth_root), "--version", "v1.0-synth", "--out", str(out / "depth"),
          "--final-dim", "64", "176", "--downsample", "16", "--downsample", "8", "--workers", "1"])
    return {"root": Path(synth_root), "gt": out / "gt", "depth": out / "depth"}


@pytest.fixture(scope="session")
def trained_run(train_inputs, tmp_path_factory):
    """A tiny LAPTNet (all five default classes, factors 16 and 8) trained briefly on the train split."""
    from laptnet_cli.cli import main

    run = tmp_path_factory.mktemp("trained") / "run"
    main(["train", "--dataroot", str(train_inputs["root"]), "--version", "v1.0-synth", "--gt", str(train_inputs["gt"]),
          "--depth", str(train_inputs["depth"]), "--out", str(run), "--encoder", "resnet18", "--encoder-width", "8",
          "--channels", "16", "--decoder-width", "8", "--downsample", "16", "--downsample", "8", "--steps", "20",
          "--val-every", "20", "--lr", "3e-3", "--workers", "0"])
    return run
