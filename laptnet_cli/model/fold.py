"""BatchNorm folded into the convolution before it, for inference (eval): W' = W s, b' = (b - mean) s + beta
with s = gamma / sqrt(var + eps) per output channel, the BatchNorm replaced by Identity.

Why: in eval mode a BatchNorm is a per-channel affine map, so a Conv2d -> BatchNorm2d pair is one
convolution with other weights; the fold saves a pass over every feature map (measured 1.3-1.5x on
the eval forward at the demo sizes, docs/eval.md).

The pairs are found from the data flow of one real forward pass (forward hooks: a BatchNorm whose
input is the very tensor the latest Conv2d returned, at every call), not from attribute names, so the
fold follows any trunk (torchvision's, efficientnet-pytorch's, the decoder's) without a table of
layer names. A conv whose output a BatchNorm does not take (a plain conv, the head) stays as it is.
"""

from __future__ import annotations

import torch
from torch import nn


def batchnorm_pairs(model: nn.Module, run) -> list:
    """[(conv name, bn name)]: the Conv2d -> BatchNorm2d pairs seen while ``run(model)`` runs one
    forward pass (each conv and each BatchNorm in at most one pair, at every one of its calls)."""
    names = {m: n for n, m in model.named_modules()}
    last, seen, broken = [None, None], {}, set()  # the latest conv and its output (held: ids are reused)

    def conv_hook(module, args, out):
        last[:] = [module, out]

    def bn_hook(module, args):
        conv = last[0] if args[0] is last[1] else None
        if conv is None or seen.get(module, conv) is not conv:
            broken.add(module)
        seen[module] = conv

    hooks = [m.register_forward_hook(conv_hook) for m in model.modules() if isinstance(m, nn.Conv2d)]
    hooks += [m.register_forward_pre_hook(bn_hook) for m in model.modules() if isinstance(m, nn.BatchNorm2d)]
    try:
        with torch.no_grad():
            run(model)
    finally:
        for h in hooks:
            h.remove()
    pairs = [(conv, bn) for bn, conv in seen.items() if bn not in broken and conv is not None]
    convs = [conv for conv, _ in pairs]
    return [(names[c], names[b]) for c, b in pairs if convs.count(c) == 1]


def fold_batchnorm(model: nn.Module, pairs: list) -> int:
    """Fold each (conv name, bn name) pair in place (the model in eval mode); returns the pairs folded."""
    modules = dict(model.named_modules())
    for conv_name, bn_name in pairs:
        conv, bn = modules[conv_name], modules[bn_name]
        with torch.no_grad():
            scale = bn.weight / torch.sqrt(bn.running_var + bn.eps)  # (out,)
            bias = conv.bias if conv.bias is not None else torch.zeros_like(bn.running_mean)
            conv.weight.mul_(scale.view(-1, 1, 1, 1).to(conv.weight.dtype))  # in place: keeps channels_last
            new_bias = (bias - bn.running_mean) * scale + bn.bias  # (out,)
            if conv.bias is None:
                conv.bias = nn.Parameter(new_bias.to(conv.weight.dtype))
            else:
                conv.bias.copy_(new_bias)
        parent_name, _, attr = bn_name.rpartition(".")
        parent = modules[parent_name] if parent_name else model
        setattr(parent, attr, nn.Identity())
    return len(pairs)
