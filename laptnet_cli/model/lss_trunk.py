"""EfficientNet-B0 with Lift-Splat-Shoot's numerics: the trunk of the trunk style ``lss``.

LSS builds its camera trunk with efficientnet-pytorch 0.7.1 (``EfficientNet.from_pretrained(
"efficientnet-b0")``). Its arithmetic differs from torchvision's EfficientNet-B0 (the style
``torchvision`` of :mod:`laptnet_cli.model.encoder`), and a released LSS model only reproduces
its numbers with the arithmetic it was trained with:

- TensorFlow "same" padding computed once, for a 224-pixel input (image size halved at each
  stride-2 layer), and kept whatever the real input size: a stride-2 3x3 conv pads 0 before and
  1 after, a stride-2 5x5 conv 1 before and 2 after (torchvision: 1 and 2 on both sides);
- BatchNorm eps 1e-3, momentum 0.01 (torchvision: 1e-5, 0.1);
- swish (= SiLU) everywhere, SE squeeze width ``max(1, int(in * 0.25))``;
- drop-connect in training on the residual blocks, block k of 16 dropped with probability
  ``0.2 * k / 16``, the mask ``floor(keep + U[0, 1))`` per sample, survivors scaled by 1/keep.

The module and parameter names are efficientnet-pytorch's (``_conv_stem``, ``_bn0``,
``_blocks.N._expand_conv`` ...), so an LSS state dict maps onto it name for name; the
classifier head (``_conv_head``, ``_bn1``, ``_fc``) is not built: LSS never runs it.

forward (B, 3, H, W) -> {2: 16, 4: 24, 8: 40, 16: 112, 32: 320 channels}: efficientnet-pytorch's
endpoints ``reduction_1`` .. ``reduction_5`` (the last block output before each stride-2 block, and
the last block's output).
"""

from __future__ import annotations

import math
from typing import ClassVar

import torch
import torch.nn.functional as F
from torch import Tensor, nn

#: The image size efficientnet-pytorch's static padding is computed for (EfficientNet-B0's resolution).
PADDING_IMAGE_SIZE = 224
BN_EPS, BN_MOMENTUM = 1e-3, 0.01
DROP_CONNECT_RATE = 0.2


def same_padding(size: int, kernel: int, stride: int) -> tuple[int, int]:
    """TF "same" padding (before, after) of one axis of length ``size``: the output has
    ceil(size / stride) samples, the odd pixel of padding goes after."""
    total = max((math.ceil(size / stride) - 1) * stride + kernel - size, 0)
    return total // 2, total - total // 2


class StaticSameConv2d(nn.Conv2d):
    """A conv with fixed zero padding (left, right, top, bottom), computed for ``image_size``
    (a square side), not for the input it gets (efficientnet-pytorch's Conv2dStaticSamePadding)."""

    def __init__(self, cin: int, cout: int, kernel: int, stride: int = 1, image_size: int = 1, groups: int = 1,
                 bias: bool = False):
        super().__init__(cin, cout, kernel, stride, 0, groups=groups, bias=bias)
        before, after = same_padding(image_size, kernel, stride)
        self.pad = (before, after, before, after)

    def forward(self, x: Tensor) -> Tensor:
        if any(self.pad):
            x = F.pad(x, self.pad)  # (B, C, H + top + bottom, W + left + right)
        return super().forward(x)


def _bn(channels: int) -> nn.BatchNorm2d:
    return nn.BatchNorm2d(channels, eps=BN_EPS, momentum=BN_MOMENTUM)


class LSSMBConv(nn.Module):
    """efficientnet-pytorch's MBConvBlock: [1x1 expand, BN, swish] -> depthwise kxk, BN, swish ->
    SE -> 1x1 project, BN (+ drop-connect and input on a residual block).

    ``image_size``: the side of the block's input at the 224-pixel reference (for the padding).
    Drop-connect masks come from ``generator`` (:func:`laptnet_cli.model.encoder.set_stochastic_generator`)
    or torch's global generator, drawn as efficientnet-pytorch draws them.
    """

    generator: torch.Generator | None = None

    def __init__(self, cin: int, cout: int, expand: int, kernel: int, stride: int, image_size: int,
                 drop_prob: float):
        super().__init__()
        hidden = cin * expand
        if expand != 1:
            self._expand_conv = StaticSameConv2d(cin, hidden, 1, image_size=image_size)
            self._bn0 = _bn(hidden)
        self._depthwise_conv = StaticSameConv2d(hidden, hidden, kernel, stride, image_size, groups=hidden)
        self._bn1 = _bn(hidden)
        squeeze = max(1, int(cin * 0.25))
        self._se_reduce = StaticSameConv2d(hidden, squeeze, 1, bias=True)
        self._se_expand = StaticSameConv2d(squeeze, hidden, 1, bias=True)
        self._project_conv = StaticSameConv2d(hidden, cout, 1)
        self._bn2 = _bn(cout)
        self.expand = expand
        self.residual = stride == 1 and cin == cout
        self.drop_prob = drop_prob

    def forward(self, x: Tensor) -> Tensor:
        y = x
        if self.expand != 1:
            y = F.silu(self._bn0(self._expand_conv(y)))  # (B, hidden, H, W)
        y = F.silu(self._bn1(self._depthwise_conv(y)))  # (B, hidden, H/s, W/s)
        s = self._se_expand(F.silu(self._se_reduce(F.adaptive_avg_pool2d(y, 1))))  # (B, hidden, 1, 1)
        y = self._bn2(self._project_conv(torch.sigmoid(s) * y))  # (B, cout, H/s, W/s)
        if not self.residual:
            return y
        if self.training and self.drop_prob > 0:
            keep = 1.0 - self.drop_prob
            draw = torch.rand((y.shape[0], 1, 1, 1), dtype=y.dtype, device=y.device, generator=self.generator)
            y = y / keep * torch.floor(keep + draw)  # (B, cout, H, W): whole samples dropped
        return y + x


class EfficientNetB0LSSTrunk(nn.Module):
    """EfficientNet-B0 as efficientnet-pytorch 0.7.1 builds it (names, padding, BN, swish), stem
    and the 16 blocks. forward (B, 3, H, W) -> {factor: (B, C_f, ~H/f, ~W/f)} (module docstring)."""

    #: (expand, kernel, stride, out channels, blocks) per stage; the B0 table of the paper.
    STAGES = ((1, 3, 1, 16, 1), (6, 3, 2, 24, 2), (6, 5, 2, 40, 2), (6, 3, 2, 80, 3),
              (6, 5, 1, 112, 3), (6, 5, 2, 192, 4), (6, 3, 1, 320, 1))  # fmt: skip
    #: index of the block whose output is the endpoint at each factor (reduction_1 .. reduction_5).
    TAPS: ClassVar[dict[int, int]] = {0: 2, 2: 4, 4: 8, 10: 16, 15: 32}
    channels: ClassVar[dict[int, int]] = {2: 16, 4: 24, 8: 40, 16: 112, 32: 320}

    def __init__(self):
        super().__init__()
        size = PADDING_IMAGE_SIZE
        self._conv_stem = StaticSameConv2d(3, 32, 3, 2, size)
        self._bn0 = _bn(32)
        size = math.ceil(size / 2)
        blocks: list[nn.Module] = []
        total = sum(s[4] for s in self.STAGES)
        cin = 32
        for expand, kernel, stride, cout, repeats in self.STAGES:
            for k in range(repeats):
                s = stride if k == 0 else 1
                blocks.append(LSSMBConv(cin, cout, expand, kernel, s, size, DROP_CONNECT_RATE * len(blocks) / total))
                size, cin = math.ceil(size / s), cout
        self._blocks = nn.ModuleList(blocks)  # initialised by its CameraEncoder (init_convs)

    def forward(self, x: Tensor) -> dict[int, Tensor]:
        x = F.silu(self._bn0(self._conv_stem(x)))  # (B, 32, ~H/2, ~W/2)
        out = {}
        for index, block in enumerate(self._blocks):
            x = block(x)
            if index in self.TAPS:
                out[self.TAPS[index]] = x
        return out
