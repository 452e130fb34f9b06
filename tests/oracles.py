"""The test oracles (external packages a test compares against: the nuscenes-devkit, efficientnet-pytorch,
onnxruntime, torchvision): ``require`` imports one, skipping the test where it is missing, except under CI.

Why: CI installs every oracle (README's test command), so there a test that skipped because its oracle
did not import would pass while proving nothing; with the environment variable CI set it fails instead.
Here, not in conftest.py, so that ``from oracles import require`` names one module (tests/ and
tests/faults/ both have a conftest.py, and pytest swaps which one ``import conftest`` finds).
"""

from __future__ import annotations

import importlib
import os

import pytest

#: The oracles' import names and what installs them.
PACKAGES = {"nuscenes": "nuscenes-devkit", "efficientnet_pytorch": "efficientnet-pytorch",
            "onnxruntime": "onnxruntime", "torchvision": "torchvision"}


def in_ci() -> bool:
    """The environment variable CI is set (to anything but empty, 0, false or no): .ci/run sets CI=true."""
    return os.environ.get("CI", "").strip().lower() not in ("", "0", "false", "no")


def require(module: str):
    """Import ``module`` (``"nuscenes"``, ``"nuscenes.utils.data_classes"``, ...) and return it. Where it
    does not import: under CI the test fails, elsewhere it is skipped. At a module's top it skips or
    fails the whole module."""
    try:
        return importlib.import_module(module)
    except ImportError as exc:
        package = PACKAGES.get(module.partition(".")[0], module.partition(".")[0])
        what = f"the test oracle {package} does not import ({module}: {exc})"
        if in_ci():
            pytest.fail(f"{what}; CI is set, where every oracle must be installed (README's test command)",
                        pytrace=False)
        pytest.skip(what, allow_module_level=True)


def require_torchvision():
    """torchvision's Python models beside this project's CPU torch: its two C++ op schemas
    (``torchvision::nms``, ``torchvision::qnms``) are declared first, which its import looks for; then
    :func:`require`. Declared once per process (the Library object is kept: dropping it undeclares them)."""
    import sys

    import torch

    if "torchvision" not in sys.modules and not _TORCHVISION_SCHEMAS:
        try:
            lib = torch.library.Library("torchvision", "DEF")
            lib.define("nms(Tensor dets, Tensor scores, float iou_threshold) -> Tensor")
            lib.define("qnms(Tensor dets, Tensor scores, float iou_threshold) -> Tensor")
            _TORCHVISION_SCHEMAS.append(lib)
        except RuntimeError:  # declared already (torchvision's own C++ ops, or another declaration)
            pass
    return require("torchvision")


_TORCHVISION_SCHEMAS: list = []
