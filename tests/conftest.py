"""Shared fixtures: one small synthetic nuScenes-format dataset for the whole test session."""

from __future__ import annotations

import pytest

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
