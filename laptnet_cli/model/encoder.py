"""Camera image encoders: an ImageNet trunk plus a small top-down head (LSS's CamEncode).

The trunks are written here in plain torch (no torchvision), with torchvision's module names, so
that torchvision's ImageNet weights load by name through :func:`load_pretrained`:

- ``efficientnet-b0``: ``torchvision.models.efficientnet_b0().features[0:8]`` (the 1x1 head conv
  ``features.8`` and the classifier are not used);
- ``resnet18``: ``torchvision.models.resnet18()`` up to ``layer4`` (no ``fc``), with an optional
  ``base_width`` (64 = torchvision) for small CPU demo models.

The head follows LSS: the 1/32 stage is upsampled to the 1/16 stage, concatenated with it and
passed through :class:`Up` (two 3x3 conv + BN + ReLU), then a 1x1 conv gives ``out_channels``
(unconstrained, so that LSS can read depth logits from it). For more factors (e.g. 16 and 8) the
chain goes on downwards: 1/16 head features upsampled, fused with the 1/8 stage, and so on.

Inputs are RGB images normalised with the ImageNet mean and standard deviation, as the
torchvision weights expect.

Exporting the weights (on any machine with torchvision; this project never imports it)::

    python -c "import torch, torchvision as tv; m = tv.models.efficientnet_b0(weights='IMAGENET1K_V1'); \
torch.save(m.state_dict(), 'efficientnet_b0.pth')"
    python -c "import torch, torchvision as tv; m = tv.models.resnet18(weights='IMAGENET1K_V1'); \
torch.save(m.state_dict(), 'resnet18.pth')"
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import ClassVar

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from laptnet_cli.conventions import TRUNK_STYLES
from laptnet_cli.errors import LaptnetError
from laptnet_cli.model.lss_trunk import EfficientNetB0LSSTrunk, LSSMBConv

ENCODER_NAMES = ("efficientnet-b0", "resnet18")
#: Output factors the head can produce (the trunks have a stage at each of them).
ENCODER_FACTORS = (4, 8, 16)


class ModelError(LaptnetError, ValueError):
    """A bad model option or weights file: a one-line message for a person (also a ValueError)."""


# --------------------------------------------------------------------------------------------
# Building blocks (torchvision names: Conv2dNormActivation is a Sequential of conv, norm, act)


class ConvNormAct(nn.Sequential):
    """conv (no bias) -> BN -> activation; children 0, 1, 2 like torchvision's Conv2dNormActivation."""

    def __init__(self, cin: int, cout: int, kernel: int, stride: int = 1, groups: int = 1, act: type | None = nn.SiLU):
        layers = [
            nn.Conv2d(cin, cout, kernel, stride, (kernel - 1) // 2, groups=groups, bias=False),
            nn.BatchNorm2d(cout),
        ]
        if act is not None:
            layers.append(act(inplace=True))
        super().__init__(*layers)


class SqueezeExcitation(nn.Module):
    """Channel gating from the global average (EfficientNet's SE); names fc1, fc2 as torchvision."""

    def __init__(self, channels: int, squeeze: int):
        super().__init__()
        self.fc1 = nn.Conv2d(channels, squeeze, 1)
        self.fc2 = nn.Conv2d(squeeze, channels, 1)

    def forward(self, x: Tensor) -> Tensor:
        s = F.adaptive_avg_pool2d(x, 1)  # (B, C, 1, 1)
        s = torch.sigmoid(self.fc2(F.silu(self.fc1(s))))  # (B, C, 1, 1)
        return x * s


class MBConv(nn.Module):
    """Inverted residual: [1x1 expand] -> depthwise kxk -> SE -> 1x1 project (+ input).

    Stochastic depth ("row" mode: a whole sample's residual branch dropped with probability p,
    the survivors scaled by 1/(1-p)) acts in training only; it has no weights. Its masks are drawn
    from ``generator`` (set by :func:`set_stochastic_generator`; the training loop seeds it from
    (seed, step), so a resumed run draws what an uninterrupted one did) or, when None, from
    torch's global generator.
    """

    generator: torch.Generator | None = None

    def __init__(self, cin: int, cout: int, expand: int, kernel: int, stride: int, drop_prob: float):
        super().__init__()
        hidden = cin * expand
        layers: list[nn.Module] = []
        if hidden != cin:
            layers.append(ConvNormAct(cin, hidden, 1))
        layers += [
            ConvNormAct(hidden, hidden, kernel, stride, groups=hidden),
            SqueezeExcitation(hidden, max(1, cin // 4)),
            ConvNormAct(hidden, cout, 1, act=None),
        ]
        self.block = nn.Sequential(*layers)
        self.residual = stride == 1 and cin == cout
        self.drop_prob = drop_prob

    def forward(self, x: Tensor) -> Tensor:
        y = self.block(x)
        if not self.residual:
            return y
        if self.training and self.drop_prob > 0:
            keep = 1.0 - self.drop_prob
            mask = torch.empty((y.shape[0], 1, 1, 1), device=y.device, dtype=y.dtype)
            mask.bernoulli_(keep, generator=self.generator)  # (B, 1, 1, 1)
            y = y * mask / keep
        return y + x


def set_stochastic_generator(module: nn.Module, generator: torch.Generator | None) -> int:
    """Make every random draw of ``module``'s layers in training (stochastic depth) come from
    ``generator`` (on the module's device; None: torch's global generator again). Returns the number
    of layers that draw. The model itself holds no seed: its caller decides what a draw depends on."""
    layers = [m for m in module.modules() if isinstance(m, (MBConv, LSSMBConv))]
    for m in layers:
        m.generator = generator
    return len(layers)


class EfficientNetB0Trunk(nn.Module):
    """EfficientNet-B0 stages 0..7 as ``features`` (torchvision's names and shapes).

    forward (B, 3, H, W) -> {2: 16 ch, 4: 24 ch, 8: 40 ch, 16: 112 ch, 32: 320 ch} at 1/factor.
    """

    #: (expand, kernel, stride, out channels, blocks) per stage; the B0 table of the paper.
    STAGES = ((1, 3, 1, 16, 1), (6, 3, 2, 24, 2), (6, 5, 2, 40, 2), (6, 3, 2, 80, 3),
              (6, 5, 1, 112, 3), (6, 5, 2, 192, 4), (6, 3, 1, 320, 1))  # fmt: skip
    #: factor -> index in ``features`` of the last stage at that resolution.
    TAPS: ClassVar[dict[int, int]] = {2: 1, 4: 2, 8: 3, 16: 5, 32: 7}
    channels: ClassVar[dict[int, int]] = {2: 16, 4: 24, 8: 40, 16: 112, 32: 320}

    def __init__(self, drop_prob: float = 0.2):
        super().__init__()
        layers: list[nn.Module] = [ConvNormAct(3, 32, 3, 2)]
        total = sum(s[4] for s in self.STAGES)
        cin, block_id = 32, 0
        for expand, kernel, stride, cout, blocks in self.STAGES:
            stage = []
            for k in range(blocks):
                # Deeper blocks are dropped more often: p grows linearly to drop_prob (torchvision's rule).
                stage.append(MBConv(cin, cout, expand, kernel, stride if k == 0 else 1, drop_prob * block_id / total))
                cin, block_id = cout, block_id + 1
            layers.append(nn.Sequential(*stage))
        self.features = nn.Sequential(*layers)
        init_convs(self)

    def forward(self, x: Tensor) -> dict[int, Tensor]:
        taps = {index: factor for factor, index in self.TAPS.items()}
        out = {}
        for index, layer in enumerate(self.features):
            x = layer(x)
            if index in taps:
                out[taps[index]] = x
        return out


class BasicBlock(nn.Module):
    """ResNet basic block: 3x3 conv-BN-ReLU, 3x3 conv-BN, + (downsampled) input, ReLU."""

    def __init__(self, cin: int, cout: int, stride: int = 1):
        super().__init__()
        self.conv1 = nn.Conv2d(cin, cout, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(cout)
        self.conv2 = nn.Conv2d(cout, cout, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(cout)
        self.downsample = None
        if stride != 1 or cin != cout:
            self.downsample = nn.Sequential(nn.Conv2d(cin, cout, 1, stride, bias=False), nn.BatchNorm2d(cout))

    def forward(self, x: Tensor) -> Tensor:
        y = F.relu(self.bn1(self.conv1(x)), inplace=True)
        y = self.bn2(self.conv2(y))
        skip = x if self.downsample is None else self.downsample(x)
        return F.relu(y + skip, inplace=True)


def resnet_layer(cin: int, cout: int, stride: int, blocks: int = 2) -> nn.Sequential:
    """A ResNet-18 stage: ``blocks`` basic blocks, the first one strided."""
    return nn.Sequential(BasicBlock(cin, cout, stride), *[BasicBlock(cout, cout) for _ in range(blocks - 1)])


class ResNet18Trunk(nn.Module):
    """ResNet-18 up to layer4 with torchvision's names; channels w, 2w, 4w, 8w for base width w.

    forward (B, 3, H, W) -> {4: w, 8: 2w, 16: 4w, 32: 8w channels} at 1/factor.
    """

    def __init__(self, base_width: int = 64):
        super().__init__()
        w = base_width
        self.conv1 = nn.Conv2d(3, w, 7, 2, 3, bias=False)
        self.bn1 = nn.BatchNorm2d(w)
        self.layer1 = resnet_layer(w, w, 1)
        self.layer2 = resnet_layer(w, 2 * w, 2)
        self.layer3 = resnet_layer(2 * w, 4 * w, 2)
        self.layer4 = resnet_layer(4 * w, 8 * w, 2)
        self.channels = {4: w, 8: 2 * w, 16: 4 * w, 32: 8 * w}
        init_convs(self)

    def forward(self, x: Tensor) -> dict[int, Tensor]:
        x = F.relu(self.bn1(self.conv1(x)), inplace=True)  # (B, w, H/2, W/2)
        x4 = self.layer1(F.max_pool2d(x, 3, 2, 1))  # (B, w, H/4, W/4)
        x8 = self.layer2(x4)  # (B, 2w, H/8, W/8)
        x16 = self.layer3(x8)  # (B, 4w, H/16, W/16)
        x32 = self.layer4(x16)  # (B, 8w, H/32, W/32)
        return {4: x4, 8: x8, 16: x16, 32: x32}


def init_convs(module: nn.Module, zero_init_residual: bool = False) -> None:
    """He init (fan_out) for convs, BN at identity; optionally each block's last BN at 0 so that
    every residual block starts as the identity (LSS's BEV trunk does this)."""
    for m in module.modules():
        if isinstance(m, nn.Conv2d):
            nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
            if m.bias is not None:
                nn.init.zeros_(m.bias)
        elif isinstance(m, nn.BatchNorm2d):
            nn.init.ones_(m.weight)
            nn.init.zeros_(m.bias)
    if zero_init_residual:
        for m in module.modules():
            if isinstance(m, BasicBlock):
                nn.init.zeros_(m.bn2.weight)


class Up(nn.Module):
    """Upsample the deeper map to the skip's size (bilinear, align_corners as LSS), concatenate
    [skip, up], then two 3x3 conv + BN + ReLU."""

    def __init__(self, cin: int, cout: int):
        super().__init__()
        self.conv = nn.Sequential(
            nn.Conv2d(cin, cout, 3, 1, 1, bias=False),
            nn.BatchNorm2d(cout),
            nn.ReLU(inplace=True),
            nn.Conv2d(cout, cout, 3, 1, 1, bias=False),
            nn.BatchNorm2d(cout),
            nn.ReLU(inplace=True),
        )

    def forward(self, deep: Tensor, skip: Tensor) -> Tensor:
        up = F.interpolate(deep, size=skip.shape[-2:], mode="bilinear", align_corners=True)  # (B, Cd, hs, ws)
        return self.conv(torch.cat([skip, up], 1))  # (B, cout, hs, ws)


# --------------------------------------------------------------------------------------------


class CameraEncoder(nn.Module):
    """Images -> C-channel feature maps at each requested factor.

    name: ``efficientnet-b0`` or ``resnet18``; factors: a subset of (4, 8, 16); base_width:
    ResNet-18 base width (64 = torchvision; EfficientNet-B0 only has 64, i.e. its own widths);
    head_channels: width of the 1/16 head (LSS: 512; default 512 or 8 * base_width), halved
    at each finer factor; trunk_style (efficientnet-b0): ``torchvision`` (its names and numerics)
    or ``lss`` (efficientnet-pytorch's, as Lift-Splat-Shoot runs it: :mod:`laptnet_cli.model.lss_trunk`).
    forward (B*N, 3, fH, fW) -> {d: (B*N, out_channels, fH/d, fW/d)}.
    """

    def __init__(
        self,
        name: str,
        out_channels: int = 64,
        factors: Sequence[int] = (16,),
        base_width: int = 64,
        head_channels: int | None = None,
        trunk_style: str = "torchvision",
    ):
        super().__init__()
        factors = tuple(sorted({int(f) for f in factors}, reverse=True))
        if not factors or any(f not in ENCODER_FACTORS for f in factors):
            raise ModelError(f"factors: expected a subset of {ENCODER_FACTORS}, got {factors}")
        if trunk_style not in TRUNK_STYLES:
            raise ModelError(f"trunk_style: expected one of {', '.join(TRUNK_STYLES)}, got '{trunk_style}'")
        if trunk_style == "lss" and name != "efficientnet-b0":
            raise ModelError(f"trunk_style: 'lss' is efficientnet-pytorch's efficientnet-b0, not {name}")
        if name == "efficientnet-b0":
            if base_width != 64:
                raise ModelError(f"base_width: efficientnet-b0 has its own widths (64 only), got {base_width}")
            if trunk_style == "lss":
                self.trunk: nn.Module = EfficientNetB0LSSTrunk()
                init_convs(self.trunk)
            else:
                self.trunk = EfficientNetB0Trunk()
            head = head_channels or 512
        elif name == "resnet18":
            if base_width < 1:
                raise ModelError(f"base_width: expected >= 1, got {base_width}")
            self.trunk = ResNet18Trunk(base_width)
            head = head_channels or 8 * base_width
        else:
            raise ModelError(f"encoder: expected one of {', '.join(ENCODER_NAMES)}, got '{name}'")
        self.name, self.factors, self.out_channels, self.trunk_style = name, factors, out_channels, trunk_style
        ch = self.trunk.channels
        # Top-down chain 32 -> 16 -> 8 -> 4, as far down as the finest requested factor.
        self.levels = tuple(d for d in ENCODER_FACTORS[::-1] if d >= factors[-1])  # e.g. (16, 8)
        self.up = nn.ModuleDict()
        self.out = nn.ModuleDict()
        deep = ch[32]
        for d in self.levels:
            width = max(head * d // 16, out_channels)
            self.up[str(d)] = Up(deep + ch[d], width)
            if d in factors:
                self.out[str(d)] = nn.Conv2d(width, out_channels, 1)
            deep = width
        init_convs(self.up)

    def forward(self, images: Tensor) -> dict[int, Tensor]:
        fH, fW = images.shape[-2:]
        for d in self.factors:
            if fH % d or fW % d:
                raise ValueError(f"images: {fH}x{fW} is not a multiple of factor {d}")
        stem = next(m for m in self.trunk.modules() if isinstance(m, nn.Conv2d)).weight  # 3x3 or 7x7
        if stem.is_contiguous(memory_format=torch.channels_last) and not stem.is_contiguous():
            images = images.contiguous(memory_format=torch.channels_last)  # follow a channels_last model
        stages = self.trunk(images)  # {factor: (B*N, C_f, fH/f, fW/f)}
        x = stages[32]
        out = {}
        for d in self.levels:
            x = self.up[str(d)](x, stages[d])  # (B*N, width_d, fH/d, fW/d)
            if d in self.factors:
                out[d] = self.out[str(d)](x)  # (B*N, out_channels, fH/d, fW/d)
        return out


# --------------------------------------------------------------------------------------------
# Pretrained weights


@dataclass
class PretrainedReport:
    """What :func:`load_pretrained` did, in the trunk's (torchvision's) key names.

    loaded: keys copied from the file. missing: trunk keys not loaded (absent from the file, or
    in ``mismatched``). mismatched: ``"key: file (shape) vs model (shape)"``. unexpected: file keys
    the trunk does not have. ignored: the ImageNet classifier head, which the encoder never uses.

    The counts a person reads are of *weights*: BatchNorm ``num_batches_tracked`` counters are
    copied when the file has them but are neither loaded weights nor missing ones.
    """

    source: str  # where the state dict came from (its file)
    loaded: list[str] = field(default_factory=list)
    missing: list[str] = field(default_factory=list)
    mismatched: list[str] = field(default_factory=list)
    unexpected: list[str] = field(default_factory=list)
    ignored: list[str] = field(default_factory=list)
    trunk_weights: int = 0  # the trunk's tensors that are weights (not BN counters)

    @property
    def weights_loaded(self) -> list[str]:
        """Loaded keys that are weights (not BatchNorm counters)."""
        return [k for k in self.loaded if not _is_counter(k)]

    @property
    def absent(self) -> list[str]:
        """Trunk weights the file does not have at all."""
        wrong = {m.split(":", 1)[0] for m in self.mismatched}
        return [k for k in self.missing if k not in wrong and not _is_counter(k)]

    @property
    def unused(self) -> list[str]:
        """File tensors not copied: of another shape, unknown to the trunk, or the classifier head."""
        return [m.split(":", 1)[0] for m in self.mismatched] + self.unexpected + self.ignored

    @property
    def fits(self) -> bool:
        """Every trunk weight was loaded (none absent, none of another shape)."""
        return not self.absent and not self.mismatched

    def summary(self) -> str:
        def some(keys: list[str]) -> str:
            return f" ({', '.join(keys[:3])}{', ...' if len(keys) > 3 else ''})" if keys else ""

        return (
            f"{len(self.weights_loaded)} of the trunk's {self.trunk_weights} weights loaded, "
            f"{len(self.absent)} not in the file{some(self.absent)}, "
            f"{len(self.mismatched)} of another shape{some(self.mismatched)}; "
            f"{len(self.unused)} file tensors not used{some(self.unexpected)}"
            + (f", {len(self.ignored)} of them the ImageNet classifier head" if self.ignored else "")
        )


def _is_counter(key: str) -> bool:
    return key.endswith("num_batches_tracked")


#: torchvision keys of the classification head that the encoder drops on purpose.
_HEAD_PREFIXES = {"efficientnet-b0": ("features.8.", "classifier."), "resnet18": ("fc.",),
                  "efficientnet-b0/lss": ("_conv_head.", "_bn1.", "_fc.")}  # efficientnet-pytorch's names


def _trunk_key(key: str, trunk_keys: set[str]) -> str:
    """A file key -> the trunk's name for it: drops ``module.`` (DDP) and anything up to
    ``trunk.`` (a saved CameraEncoder or model), and adds ``features.`` to a bare EfficientNet
    ``features`` state dict (``0.0.weight``)."""
    while key.startswith("module."):
        key = key[len("module.") :]
    if "trunk." in key:
        key = key.split("trunk.", 1)[1]
    if key not in trunk_keys and f"features.{key}" in trunk_keys:
        key = f"features.{key}"
    return key


def load_pretrained(encoder: CameraEncoder, state: dict, source: str = "state dict") -> PretrainedReport:
    """Load a torchvision state dict (``{name: tensor}``, read from its file by
    :func:`laptnet_cli.checkpoint.read_state_dict`: model/ reads no file) into ``encoder.trunk`` by name;
    never raises on a partial match (the report says what happened), raises :class:`ModelError` (a
    ValueError) when ``state`` is not a mapping of names to tensors. ``source`` names it in the report."""
    if not isinstance(state, dict) or not all(isinstance(v, Tensor) for v in state.values()):
        raise ModelError(f"{source}: not a state dict (expected a mapping of names to tensors)")

    own = encoder.trunk.state_dict()
    report = PretrainedReport(source)
    matched: dict[str, Tensor] = {}
    style = encoder.name if encoder.trunk_style == "torchvision" else f"{encoder.name}/lss"
    own_keys, head_prefixes = set(own), _HEAD_PREFIXES[style]
    for file_key, tensor in state.items():
        key = _trunk_key(str(file_key), own_keys)
        if key not in own:
            (report.ignored if key.startswith(head_prefixes) else report.unexpected).append(str(file_key))
        elif tensor.shape != own[key].shape:
            report.mismatched.append(f"{key}: file {tuple(tensor.shape)} vs model {tuple(own[key].shape)}")
        else:
            matched[key] = tensor
    encoder.trunk.load_state_dict(matched, strict=False)
    report.loaded = [k for k in own if k in matched]
    report.missing = [k for k in own if k not in matched]
    report.trunk_weights = sum(not _is_counter(k) for k in own)
    return report
