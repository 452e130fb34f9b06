"""The threshold sweep (spec §7, ``--thresholds``): IoU at several probability thresholds from one pass.

A cell's probability level is q = floor(255 p + 0.5), p = sigmoid(logit), an integer 0..255 (what
``--save-predictions --probabilities`` stores); at threshold t a cell is positive iff q >= floor(255 t + 0.5).
q is computed from the logit without rounding p: q >= k iff logit >= log((k - 0.5) / (255.5 - k)), so q is the
number of those 255 boundaries the logit reaches (a float64 sigmoid, then the two boundaries beside its level
compared), exact up to float64's rounding of the boundaries, which no float32 or bf16 logit lies that close
to. One exception, so that q >= 128 iff logit > 0 (the default decision, which q alone could not otherwise
reproduce): a logit of exactly 0 (p = 0.5, which rounds to 128) is stored as 127.

:class:`ThresholdCounts` keeps, per (row, region, class), a histogram of q over all cells and over the
label-positive cells; every threshold's intersection and union follow from cumulative sums of the two, so
any number of thresholds costs one pass and one bincount per region.
"""

from __future__ import annotations

import math

import numpy as np

from laptnet_cli.errors import LaptnetError

LEVELS = 256
#: q >= 128 iff logit > 0: the default decision in q (a probability folder's logit > 0 rows).
DEFAULT_LEVEL = 128
#: What the report says of iou_max / threshold_max (top level, CSV, table caption).
SELECTION_NOTE = ("iou_max and threshold_max are chosen on the evaluated split itself (BEVFusion's protocol): an "
                  "in-sample best case, not a held-out number")


def _boundaries() -> np.ndarray:
    """float64 (255,): the logit at which q reaches k = 1..255, log((k - 0.5) / (255.5 - k)); k = 128 gives 0."""
    k = np.arange(1, LEVELS, dtype=np.float64)
    return np.log(k - 0.5) - np.log(255.5 - k)


BOUNDARIES = _boundaries()
#: L_k for k = 0..256: -inf, the 255 boundaries, +inf (q = k iff L_k <= logit < L_(k+1), logit 0 aside).
EXTENDED = np.concatenate([[-np.inf], BOUNDARIES, [np.inf]])


def parse_thresholds(text, option: str = "--thresholds") -> list:
    """``"0.35,0.4,0.45"``, a range ``"0.35:0.65:0.05"`` (start:stop:step, stop included when the steps reach
    it to 1e-9 of a step), or both comma-separated -> increasing floats in [0, 1]; None or "" -> []."""
    if text is None or (isinstance(text, str) and not text.strip()):
        return []
    items = text if isinstance(text, (list, tuple)) else [text]
    values = []
    for item in items:
        for part in str(item).replace(" ", "").split(","):
            if part:
                values += _range(part, option) if ":" in part else [_number(part, option, text)]
    if any(not 0 <= v <= 1 for v in values):
        raise LaptnetError(f"{option}: thresholds must lie in [0, 1], got {', '.join(f'{v:g}' for v in values)}")
    if len(set(values)) != len(values):
        raise LaptnetError(f"{option}: a threshold appears twice in '{text}'")
    return sorted(values)


def _number(part: str, option: str, text) -> float:
    try:
        value = float(part)
    except ValueError:
        raise LaptnetError(f"{option}: expected numbers such as 0.35,0.4 or a range such as 0.35:0.65:0.05, got "
                           f"'{text}'") from None
    if not math.isfinite(value):
        raise LaptnetError(f"{option}: '{part}' is not a finite number")
    return value


def _range(part: str, option: str) -> list:
    pieces = part.split(":")
    if len(pieces) != 3:
        raise LaptnetError(f"{option}: a range is start:stop:step such as 0.35:0.65:0.05, got '{part}'")
    start, stop, step = (_number(p, option, part) for p in pieces)
    if step <= 0 or stop < start:
        raise LaptnetError(f"{option}: range '{part}' needs step > 0 and stop >= start")
    n = math.floor((stop - start) / step + 1e-9)  # float steps: 0.35 + 6 * 0.05 reaches 0.65
    if n > 10000:
        raise LaptnetError(f"{option}: range '{part}' gives {n + 1} thresholds (at most 10001)")
    return [round(start + i * step, 12) for i in range(n + 1)]


def threshold_level(t: float) -> int:
    """The q a cell needs to be positive at threshold ``t``: floor(255 t + 0.5)."""
    return int(math.floor(255 * float(t) + 0.5))


def probability_levels(logits):
    """uint8 q of ``logits`` (torch, any device and float dtype, or numpy): see the module docstring.

    q0 = floor(255 sigmoid(x) + 0.5) in float64 is off by at most one level, and only within float64 rounding
    of a boundary; comparing x with the boundaries beside q0 (two lookups) makes it exact: L_q <= x < L_(q+1).
    (A binary search over the 255 boundaries gives the same q at 8x the time.)"""
    if type(logits).__module__.startswith("torch"):
        if logits.device.type == "cpu":  # numpy's float64 passes are twice as fast here (measured)
            import torch

            return torch.from_numpy(probability_levels(logits.detach().float().numpy()))
        return _levels_torch(logits)
    x = np.asarray(logits, dtype=np.float64)
    with np.errstate(over="ignore"):
        q0 = np.clip(np.floor(255 / (1 + np.exp(-x)) + 0.5), 0, LEVELS - 1).astype(np.int64)
    q = q0 + (x >= EXTENDED[q0 + 1]) - (x < EXTENDED[q0]) - (x == 0)
    return q.astype(np.uint8)


def _levels_torch(logits):
    """:func:`probability_levels` on the logits' own device (CUDA: no copy to the host)."""
    import torch

    x = logits.detach().to(torch.float64)
    bounds = torch.from_numpy(EXTENDED).to(x.device)
    q0 = torch.floor(255 * torch.sigmoid(x) + 0.5).to(torch.int64).clamp_(0, LEVELS - 1)
    q = q0 + (x >= torch.take(bounds, q0 + 1)).to(torch.int64) - (x < torch.take(bounds, q0)).to(torch.int64)
    return (q - (x == 0).to(torch.int64)).to(torch.uint8)  # logit 0 -> 127 (q >= 128 iff logit > 0)


class ThresholdCounts:
    """int64 histograms of q per (row, region, class, level): ``all`` over every cell, ``pos`` over the
    label-positive cells. ``add`` takes q uint8 (B, C, H, W) and labels bool (B, C, H, W), torch or numpy, with
    :class:`~laptnet_cli.iou.IoUCounts`'s ``rows_of`` and ``regions``; :meth:`counts` gives every
    threshold's intersection and union."""

    def __init__(self, rows: int, regions: int, classes: int):
        shape = (int(rows), int(regions), int(classes), LEVELS)
        self.all = np.zeros(shape, np.int64)
        self.pos = np.zeros(shape, np.int64)

    def add(self, q, true, rows_of=None, regions=None, ignore=None) -> None:
        """``ignore`` (optional, bool like ``true``): cells left out of both histograms (``--min-visibility``)."""
        rows, n_regions, classes, _ = self.all.shape
        batch = q.shape[0]
        if tuple(q.shape) != tuple(true.shape) or q.ndim != 4 or q.shape[1] != classes:
            raise ValueError(f"ThresholdCounts.add: q and true must be (B, {classes}, H, W), got {tuple(q.shape)} "
                             f"and {tuple(true.shape)}")
        rows_of = np.ones((batch, 1), np.int64) if rows_of is None else np.asarray(rows_of, np.int64)
        if rows_of.shape != (batch, rows):
            raise ValueError(f"ThresholdCounts.add: rows_of must be ({batch}, {rows}), got {rows_of.shape}")
        per = _histograms(q, true, regions, n_regions, ignore)  # (B, regions, C, 2, LEVELS)
        self.all += np.einsum("br,bkcl->rkcl", rows_of, per[:, :, :, 0] + per[:, :, :, 1])
        self.pos += np.einsum("br,bkcl->rkcl", rows_of, per[:, :, :, 1])

    def counts(self, levels) -> tuple:
        """(intersection, union) int64 (rows, regions, classes, len(levels)) at ``levels`` (q needed, 0..256)."""
        # at_least[..., k]: cells with q >= k, k = 0..256
        def at_least(h):
            tail = np.cumsum(h[..., ::-1], axis=-1)[..., ::-1]
            return np.concatenate([tail, np.zeros((*h.shape[:-1], 1), np.int64)], axis=-1)

        levels = np.asarray(levels, dtype=np.int64)
        inter = at_least(self.pos)[..., levels]
        predicted = at_least(self.all)[..., levels]
        positives = self.pos.sum(axis=-1, keepdims=True)
        return inter, predicted + positives - inter


def _histograms(q, true, regions, n_regions: int, ignore=None) -> np.ndarray:
    """int64 (B, regions, C, 2, LEVELS): cells per (label, q), of the whole grid then each region mask; the
    cells of ``ignore`` go to one extra bin, dropped."""
    batch, classes = q.shape[:2]
    bins = batch * classes * 2 * LEVELS
    if type(q).__module__.startswith("torch"):
        import torch

        base = (torch.arange(batch * classes, device=q.device, dtype=torch.int64).view(batch, classes, 1, 1) * 2
                + torch.as_tensor(true, device=q.device).to(torch.int64)) * LEVELS + q.to(torch.int64)
        if ignore is not None:
            base = torch.where(torch.as_tensor(ignore, device=q.device), bins, base)
        masks = [None] + ([] if regions is None else [torch.as_tensor(m, device=q.device) for m in regions[1:]])
        out = [torch.bincount((base if m is None else base[:, :, m]).reshape(-1), minlength=bins + 1)[:bins]
               for m in masks]
        hist = torch.stack(out).cpu().numpy()
    else:
        base = ((np.arange(batch * classes, dtype=np.int64).reshape(batch, classes, 1, 1) * 2
                 + np.asarray(true, bool)) * LEVELS + np.asarray(q, np.int64))
        if ignore is not None:
            base = np.where(np.asarray(ignore, bool), bins, base)
        masks = [None] + ([] if regions is None else [np.asarray(m, bool) for m in regions[1:]])
        hist = np.stack([np.bincount((base if m is None else base[:, :, m]).reshape(-1),
                                     minlength=bins + 1)[:bins] for m in masks])
    if len(hist) != n_regions:
        raise ValueError(f"ThresholdCounts.add: {n_regions} regions counted, {len(hist)} given")
    return hist.reshape(n_regions, batch, classes, 2, LEVELS).transpose(1, 0, 2, 3, 4).astype(np.int64)


def threshold_cells(thresholds, inter, union) -> dict:
    """The class cell's sweep keys of one (row, region, class): ``thresholds`` (a list of ``{threshold,
    intersection, union, iou}``), ``iou_max`` and ``threshold_max`` (the smallest threshold reaching it; both
    null when every union is 0). ``inter``, ``union``: int (len(thresholds),)."""
    entries, best = [], None
    for t, i, u in zip(thresholds, np.asarray(inter).tolist(), np.asarray(union).tolist(), strict=True):
        iou = int(i) / int(u) if u else None
        entries.append({"threshold": float(t), "intersection": int(i), "union": int(u), "iou": iou})
        if iou is not None and (best is None or iou > best[1]):
            best = (float(t), iou)
    return {"thresholds": entries, "iou_max": None if best is None else best[1],
            "threshold_max": None if best is None else best[0]}


def sweep(thresholds, tcounts: ThresholdCounts | None):
    """``(thresholds, intersection, union)`` of the report's class cells (report.classes_json), or None when no
    threshold was asked for."""
    if not thresholds or tcounts is None:
        return None
    inter, union = tcounts.counts([threshold_level(t) for t in thresholds])
    return list(thresholds), inter, union

#: The manifest's ``probability`` key of a ``--probabilities`` folder: how q was made.
PROBABILITY_RULE = "q = floor(255 * sigmoid(logit) + 0.5); q = 127 where logit == 0, so q >= 128 iff logit > 0"
