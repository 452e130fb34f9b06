"""The image trunks against torchvision's own models (the oracle): the same weights loaded by name give
the same feature maps at every tap, in eval mode (random BatchNorm statistics) and, for resnet18, in
training mode (batch statistics). tests/test_model_net.py checks only their names and sizes."""

from __future__ import annotations

import torch

from laptnet_cli.model.encoder import EfficientNetB0Trunk, ResNet18Trunk
from oracles import require_torchvision


def _randomise(model: torch.nn.Module, seed: int) -> None:
    """Every weight and BatchNorm statistic drawn at random (torchvision's init leaves the statistics at 0 / 1,
    which would hide a statistic used in the wrong place)."""
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, value in model.state_dict().items():
            if value.is_floating_point():
                fresh = torch.rand(value.shape, generator=gen) + 0.5 if name.endswith("running_var") else (
                    torch.randn(value.shape, generator=gen) * (0.1 if value.dim() > 1 else 0.5))
                value.copy_(fresh)


def _images() -> torch.Tensor:
    return torch.randn(2, 3, 64, 96, generator=torch.Generator().manual_seed(1))  # (B, 3, fH, fW)


def test_resnet18_trunk_equals_torchvision_resnet18_at_every_tap():
    tv = require_torchvision()
    theirs = tv.models.resnet18(weights=None)
    _randomise(theirs, 0)
    ours = ResNet18Trunk()  # base width 64: torchvision's
    ours.load_state_dict({k: v for k, v in theirs.state_dict().items() if not k.startswith("fc.")}, strict=True)
    for train in (False, True):
        theirs.train(train), ours.train(train)
        x = _images()
        with torch.no_grad():
            got = ours(x)
            y = theirs.maxpool(theirs.relu(theirs.bn1(theirs.conv1(x))))
            expected = {}
            for factor, layer in zip((4, 8, 16, 32), (theirs.layer1, theirs.layer2, theirs.layer3, theirs.layer4),
                                     strict=True):
                y = layer(y)
                expected[factor] = y
        assert got.keys() == expected.keys()
        for factor in expected:
            assert got[factor].shape == expected[factor].shape == (2, 64 * factor // 4, 64 // factor, 96 // factor)
            torch.testing.assert_close(got[factor], expected[factor], rtol=1e-4, atol=1e-4,
                                       msg=lambda m, f=factor, t=train: f"train={t} factor {f}: {m}")


def test_efficientnet_b0_trunk_equals_torchvision_efficientnet_b0_at_every_tap():
    tv = require_torchvision()
    theirs = tv.models.efficientnet_b0(weights=None).eval()  # eval: stochastic depth off on both sides
    _randomise(theirs, 2)
    ours = EfficientNetB0Trunk().eval()
    state = {k: v for k, v in theirs.state_dict().items() if k.startswith("features.") and
             not k.startswith("features.8.")}
    ours.load_state_dict(state, strict=True)
    x = _images()
    with torch.no_grad():
        got = ours(x)
        expected, y = {}, x
        taps = {1: 2, 2: 4, 3: 8, 5: 16, 7: 32}  # features index -> factor: the last stage at each resolution
        for index in range(8):
            y = theirs.features[index](y)
            if index in taps:
                expected[taps[index]] = y
    assert got.keys() == expected.keys()
    for factor, value in expected.items():
        assert got[factor].shape == value.shape and value.shape[-2:] == (64 // factor, 96 // factor)
        torch.testing.assert_close(got[factor], value, rtol=1e-4, atol=1e-4, msg=lambda m, f=factor: f"factor {f}: {m}")
