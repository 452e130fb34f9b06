"""The training loss (``--loss``, ``--pos-weight``, ``--focal-*``), the class priors of the training split
and what they set (``--pos-weight auto``, ``--bias-init prior``).

Why priors: the default classes differ about a hundredfold in how many cells they fill (drivable_area
against human), so one positive weight for all of them under-weights the rare ones (PON weights each
class and starts each head's bias at its prior; docs/train.md, "Loss").
"""

from __future__ import annotations

import math

import numpy as np

from laptnet_cli.errors import LaptnetError

#: The default positive weight of every class (LSS's vehicle value).
DEFAULT_POS_WEIGHT = 2.13
#: ``--pos-weight auto``: w = sqrt((1 - p) / p) of the class's training prior p, clamped to this range
#: (never below plain BCE; a class without a positive cell gets the cap).
AUTO_POS_WEIGHT_RANGE = (1.0, 50.0)
#: ``--bias-init prior``: p clamped to [PRIOR_EPS, 1 - PRIOR_EPS] before the log-odds (a class never seen).
PRIOR_EPS = 1e-4
LOSSES = ("bce", "focal")
BIAS_INITS = ("default", "prior")


def parse_pos_weight(value, option: str = "--pos-weight"):
    """``--pos-weight``: a number (every class), ``auto``, or ``CLASS=W,CLASS=W`` (a dict; a TOML table
    too). Returns a float, ``"auto"`` or ``{class: float}``."""
    if isinstance(value, bool):
        raise LaptnetError(f"{option}: expected a number, 'auto' or CLASS=W,..., got {value!r}")
    if isinstance(value, (int, float)):
        return _weight(value, option)
    if isinstance(value, dict):
        if not value:
            raise LaptnetError(f"{option}: an empty table of class weights")
        return {str(k): _weight(v, f"{option} {k}") for k, v in value.items()}
    text = str(value).strip()
    if text == "auto":
        return "auto"
    if "=" not in text:
        try:
            return _weight(float(text), option)
        except ValueError:
            raise LaptnetError(f"{option}: expected a number, 'auto' or CLASS=W,..., got {value!r}") from None
    out = {}
    for part in text.split(","):
        name, sep, number = part.partition("=")
        name = name.strip()
        if not sep or not name:
            raise LaptnetError(f"{option}: '{part}' is not CLASS=W (in {value!r})")
        if name in out:
            raise LaptnetError(f"{option}: class '{name}' given twice")
        try:
            out[name] = _weight(float(number), f"{option} {name}")
        except ValueError:
            raise LaptnetError(f"{option}: '{number.strip()}' (class {name}) is not a number") from None
    return out


def _weight(value, option: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value < 0:
        raise LaptnetError(f"{option}: must be a finite number >= 0, got {value!r}")
    return float(value)


def class_priors(gt, classes, tokens) -> np.ndarray:
    """float64 (n,): each class's fraction of positive cells over the GT rows of ``tokens`` (the
    training split, as stored: before augmentation), by popcount of the packed bytes, shard by shard."""
    from laptnet_cli.gt.format import packed_positives, read_shard

    wanted, positives, rows = set(tokens), np.zeros(len(classes), np.int64), 0
    for k in range(len(gt.manifest["shards"])):
        shard = read_shard(gt._path(k), list(classes), gt.nbytes, columns=["sample_token", *classes])
        keep = np.fromiter((t in wanted for t in shard["meta"]["sample_token"]), bool)
        if keep.any():
            rows += int(keep.sum())
            positives += [int(packed_positives(shard["packed"][c][keep]).sum()) for c in classes]
    cells = rows * gt.H * gt.W
    if cells == 0:
        raise LaptnetError(f"{gt.out / 'manifest.json'}: none of the {len(wanted)} training samples is in the GT")
    return positives / cells


def auto_pos_weight(priors) -> np.ndarray:
    """``--pos-weight auto``: sqrt of the negative/positive ratio, clamped to AUTO_POS_WEIGHT_RANGE."""
    p = np.asarray(priors, np.float64)
    with np.errstate(divide="ignore"):
        ratio = np.where(p > 0, (1 - p) / np.where(p > 0, p, 1), np.inf)
    return np.clip(np.sqrt(ratio), *AUTO_POS_WEIGHT_RANGE)


def resolve_pos_weight(pos_weight, classes, priors=None) -> np.ndarray:
    """float64 (n,): the positive weight of each class (an unnamed class keeps DEFAULT_POS_WEIGHT)."""
    if pos_weight == "auto":
        return auto_pos_weight(priors)
    if isinstance(pos_weight, dict):
        return np.array([pos_weight.get(c, DEFAULT_POS_WEIGHT) for c in classes], np.float64)
    return np.full(len(classes), float(pos_weight), np.float64)


def prior_bias(priors) -> np.ndarray:
    """``--bias-init prior``: log(p / (1 - p)), p clamped to [PRIOR_EPS, 1 - PRIOR_EPS]."""
    p = np.clip(np.asarray(priors, np.float64), PRIOR_EPS, 1 - PRIOR_EPS)
    return np.log(p / (1 - p))


def set_head_bias(model, bias) -> None:
    """Write ``bias`` (n,) into the output convolution of the model's BEV decoder (every model has one)."""
    import torch

    head = model.decoder.up2[-1]
    with torch.no_grad():
        head.bias.copy_(torch.as_tensor(np.asarray(bias), dtype=head.bias.dtype))


def make_loss(cfg, pos_weight, device):
    """The loss of (logits, target), both float32 (B, n, H, W), mean over every cell."""
    import torch

    if cfg.loss == "focal":
        return FocalLoss(cfg.focal_gamma, cfg.focal_alpha)
    weight = torch.as_tensor(np.asarray(pos_weight), dtype=torch.float32, device=device).view(-1, 1, 1)
    return torch.nn.BCEWithLogitsLoss(pos_weight=weight)


class FocalLoss:
    """Lin et al.'s focal loss on logits x, t in [0, 1] (a soft target weighs the two terms):
    ``-(t a (1 - p)^g log p + (1 - t) (1 - a) p^g log(1 - p))``, p = sigmoid(x), mean over cells.
    Stable: log p and log(1 - p) are logsigmoid(x) and logsigmoid(-x), and the powers exp(g log ...)."""

    def __init__(self, gamma: float, alpha: float):
        self.gamma, self.alpha = float(gamma), float(alpha)

    def __call__(self, logits, target):
        import torch.nn.functional as F

        log_p, log_q = F.logsigmoid(logits), F.logsigmoid(-logits)  # log p, log (1 - p)
        pos = self.alpha * (self.gamma * log_q).exp() * log_p
        neg = (1 - self.alpha) * (self.gamma * log_p).exp() * log_q
        return -(target * pos + (1 - target) * neg).mean()
