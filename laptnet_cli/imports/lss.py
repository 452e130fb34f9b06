"""A Lift-Splat-Shoot state dict -> laptnet's ``lss`` model: its config and its weights (no file I/O).

LSS's ``train.py`` saves ``model.state_dict()`` of its ``LiftSplatShoot``:

- ``dx``, ``bx``, ``nx`` (3,): cell size, first cell centre and cell count of x, y, z (``gen_dx_bx``);
- ``frustum`` (D, fH/16, fW/16, 3): (u, v, depth) of every feature cell and depth bin, u and v
  ``linspace(0, fW - 1, fW/16)`` and ``linspace(0, fH - 1, fH/16)``, depth ``arange(*dbound)``;
- ``camencode.trunk.*``: efficientnet-pytorch's EfficientNet-B0 (its ``_conv_head``, ``_bn1``
  and ``_fc`` are saved but never run);
- ``camencode.up1.conv.*`` (Up(320 + 112, 512)), ``camencode.depthnet.*`` (1x1 conv to D + C);
- ``bevencode.*``: a ResNet-18 BEV trunk (conv1, bn1, layer1..3), ``up1.conv.*``, ``up2.{1,2,4}``.

Everything the model needs is read from those tensors: the grid, the z range, the depth bins,
the image size (final_dim), the downsample factor (LSS's 16), the channels C, the classes'
count, the head and decoder widths. The names map one to one onto laptnet's ``lss`` model with
``trunk_style="lss"`` (:mod:`laptnet_cli.model.lss_trunk`), ``frustum="lss"`` and
``frames="lss"``; only LSS's ``up2`` starts with its parameter-free ``nn.Upsample`` (index 0),
which laptnet's decoder runs as a function, so ``up2.1``/``up2.2``/``up2.4`` are ``up2.0``/``1``/``3``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from laptnet_cli.errors import LaptnetError

#: LSS hard-codes its camera downsample and trunk head prefixes that it saves but never runs.
LSS_DOWNSAMPLE = 16
UNUSED_TRUNK = ("camencode.trunk._conv_head.", "camencode.trunk._bn1.", "camencode.trunk._fc.")
GEOMETRY_KEYS = ("dx", "bx", "nx", "frustum")


@dataclass(frozen=True)
class LSSImport:
    """What a file gives: the model config (ModelConfig keyword arguments), the network image size,
    laptnet's state dict, and the file tensors left out (LSS's unused classifier head)."""

    model_config: dict
    final_dim: tuple[int, int]
    state_dict: dict
    unused: tuple[str, ...]


def laptnet_key(key: str) -> str | None:
    """An LSS state-dict key -> laptnet's name for it; None for a key LSS's forward never uses
    or that is geometry, not a weight."""
    if key in GEOMETRY_KEYS or key.startswith(UNUSED_TRUNK):
        return None
    if key.startswith("camencode.trunk."):
        return "encoder.trunk." + key[len("camencode.trunk."):]
    if key.startswith("camencode.up1."):
        return "encoder.up.16." + key[len("camencode.up1."):]
    if key.startswith("camencode.depthnet."):
        return "encoder.out.16." + key[len("camencode.depthnet."):]
    if key.startswith("bevencode.up2."):
        index, _, rest = key[len("bevencode.up2."):].partition(".")
        if index.isdigit() and int(index) >= 1:
            return f"decoder.up2.{int(index) - 1}.{rest}"
        return "decoder.up2." + key[len("bevencode.up2."):]
    if key.startswith("bevencode."):
        return "decoder." + key[len("bevencode."):]
    return key  # unknown to LSS: reported as not in the model


def lss_key(key: str) -> str:
    """laptnet's name -> LSS's (the inverse of :func:`laptnet_key`), for messages about missing keys."""
    for ours, theirs in (("encoder.trunk.", "camencode.trunk."), ("encoder.up.16.", "camencode.up1."),
                         ("encoder.out.16.", "camencode.depthnet.")):
        if key.startswith(ours):
            return theirs + key[len(ours):]
    if key.startswith("decoder.up2."):
        index, _, rest = key[len("decoder.up2."):].partition(".")
        return f"bevencode.up2.{int(index) + 1}.{rest}"
    if key.startswith("decoder."):
        return "bevencode." + key[len("decoder."):]
    return key


def _short(value: float) -> float:
    """A float32 value as the decimal it was written from (float32 ``0.1`` -> ``0.1``)."""
    return float(str(np.float32(value)))


def _vector(state: dict, key: str, where: str) -> np.ndarray:
    value = state[key]
    if tuple(value.shape) != (3,):
        raise LaptnetError(f"{where}: '{key}' has shape {tuple(value.shape)}, expected (3,) (x, y, z) as LSS's "
                           "gen_dx_bx")
    return value.detach().double().cpu().numpy()


def _some(keys: list[str]) -> str:
    return ", ".join(keys[:3]) + (f" (and {len(keys) - 3} more)" if len(keys) > 3 else "")


def geometry(state: dict, where: str) -> dict:
    """Grid, z range, depth bins, final_dim and downsample from ``dx``/``bx``/``nx``/``frustum``;
    LaptnetError naming ``where`` and the tensor when they are not LSS's."""
    dx, bx, nx = (_vector(state, k, where) for k in ("dx", "bx", "nx"))
    if np.any(dx <= 0) or np.any(nx < 1) or np.any(nx != np.round(nx)):
        raise LaptnetError(f"{where}: 'dx' {dx.tolist()} and 'nx' {nx.tolist()} are not cell sizes > 0 and counts >= 1")
    if int(nx[2]) != 1:
        raise LaptnetError(f"{where}: 'nx' has {int(nx[2])} z cells; LSS's BevEncode takes one z slice "
                           "(zbound of one cell), and so does laptnet's lss model")
    bounds = []
    for axis in range(3):
        step = _short(dx[axis])
        low = round(_short(bx[axis]) - step / 2, 6)
        bounds.append((low, round(low + int(nx[axis]) * step, 6), step))
    frustum = state["frustum"]
    if frustum.dim() != 4 or frustum.shape[-1] != 3 or frustum.shape[0] < 1:
        raise LaptnetError(f"{where}: 'frustum' has shape {tuple(frustum.shape)}, expected (D, fH/16, fW/16, 3)")
    D, h, w = (int(v) for v in frustum.shape[:3])
    f = frustum.detach().double().cpu()
    fW, fH = round(float(f[0, 0, -1, 0]) + 1), round(float(f[0, -1, 0, 1]) + 1)
    if w < 2 or h < 2 or fW != w * LSS_DOWNSAMPLE or fH != h * LSS_DOWNSAMPLE:
        raise LaptnetError(f"{where}: 'frustum' of {h} x {w} cells spans {fH} x {fW} pixels; LSS's create_frustum "
                           f"places 1/{LSS_DOWNSAMPLE} cells over final_dim (fH/16 x fW/16 cells, at least 2 x 2)")
    depths = f[:, 0, 0, 2].numpy()
    start = _short(depths[0])
    step = _short(depths[1] - depths[0]) if D > 1 else 1.0
    bins = (start, round(start + D * step, 6), step)
    from laptnet_cli.model.lift import depth_bin_values, frustum_pixels, num_depth_bins

    if step <= 0 or num_depth_bins(bins) != D:
        raise LaptnetError(f"{where}: 'frustum' depths {depths[:3].tolist()}... are not an arange of {D} bins")
    u, v = frustum_pixels(LSS_DOWNSAMPLE, h, w, "lss", dtype=torch.float64)
    want = torch.stack(torch.broadcast_tensors(u[None, None, :], v[None, :, None],
                                               depth_bin_values(bins, dtype=torch.float64)[:, None, None]), -1)
    if not torch.allclose(f, want, atol=1e-3):
        raise LaptnetError(f"{where}: 'frustum' is not LSS's create_frustum grid (linspace pixels by arange depths)")
    return {"xbound": bounds[0], "ybound": bounds[1], "zbound": bounds[2][:2], "depth_bins": bins,
            "final_dim": (fH, fW), "downsample": LSS_DOWNSAMPLE}


def _shape(state: dict, key: str, where: str) -> tuple:
    if key not in state:
        raise LaptnetError(f"{where}: not a Lift-Splat-Shoot state dict: missing '{key}'")
    return tuple(state[key].shape)


def convert(state, where: str) -> LSSImport:
    """LSS's state dict -> :class:`LSSImport`; LaptnetError (one line, naming ``where``) when it
    is not a mapping of names to tensors, or lacks or misshapes what LSS's model holds."""
    if not isinstance(state, dict):
        raise LaptnetError(f"{where}: not a Lift-Splat-Shoot state dict (a {type(state).__name__}, expected a "
                           "mapping of names to tensors as torch.save(model.state_dict()) writes)")
    not_tensors = [str(k) for k, v in state.items() if not isinstance(v, Tensor)]
    if not_tensors:
        raise LaptnetError(f"{where}: not a state dict: {_some(not_tensors)} not tensor(s)")
    state = {str(k)[len("module."):] if str(k).startswith("module.") else str(k): v for k, v in state.items()}
    missing = [k for k in GEOMETRY_KEYS if k not in state]
    if missing:
        raise LaptnetError(f"{where}: not a Lift-Splat-Shoot state dict: missing {_some(missing)}"
                           + ("" if any(k.startswith("camencode.") for k in state) else " and every camencode.* key"))
    geo = geometry(state, where)
    D = int(state["frustum"].shape[0])
    depthnet = _shape(state, "camencode.depthnet.weight", where)
    head = _shape(state, "camencode.up1.conv.0.weight", where)
    conv1 = _shape(state, "bevencode.conv1.weight", where)
    out = _shape(state, "bevencode.up2.4.weight", where)
    channels = depthnet[0] - D
    if channels < 1 or conv1[1] != channels:
        raise LaptnetError(f"{where}: camencode.depthnet gives {depthnet[0]} channels for {D} depth bins, but "
                           f"bevencode.conv1 takes {conv1[1]}; expected D + C and C")
    config = {"model": "lss", "encoder": "efficientnet-b0", "trunk_style": "lss", "frustum": "lss", "frames": "lss",
              "n_classes": int(out[0]), "channels": int(channels), "factors": [LSS_DOWNSAMPLE],
              "decoder_width": int(conv1[0]), "head_channels": int(head[0]),
              "depth_bins": list(geo["depth_bins"]), "xbound": list(geo["xbound"]), "ybound": list(geo["ybound"]),
              "zbound": list(geo["zbound"])}
    from laptnet_cli.model import ModelConfig, build_model

    try:
        mcfg = ModelConfig.from_dict(config)
    except LaptnetError as exc:
        raise LaptnetError(f"{where}: the file's model does not fit laptnet's lss: {exc}") from None
    with torch.random.fork_rng(devices=[]), torch.no_grad():
        want = {k: tuple(v.shape) for k, v in build_model(mcfg).state_dict().items()}
    weights, unused, unknown = {}, [], []
    for key, value in state.items():
        ours = laptnet_key(key)
        if ours is None:
            if key not in GEOMETRY_KEYS:
                unused.append(key)
        elif ours not in want:
            unknown.append(key)
        else:
            weights[ours] = value.detach().cpu().clone()
    absent = [lss_key(k) for k in want if k not in weights]
    if absent:
        raise LaptnetError(f"{where}: not a Lift-Splat-Shoot state dict: missing {_some(absent)}")
    if unknown:
        raise LaptnetError(f"{where}: not a Lift-Splat-Shoot state dict: {_some(unknown)} not in LSS's model")
    wrong = [f"{lss_key(k)} is {tuple(v.shape)}, expected {want[k]}" for k, v in weights.items()
             if tuple(v.shape) != want[k]]
    if wrong:
        raise LaptnetError(f"{where}: tensor shapes are not those of LSS's model: {_some(wrong)}")
    return LSSImport(mcfg.to_dict(), geo["final_dim"], weights, tuple(unused))
