"""Dataset-level IoU (spec §5): sums of intersections over sums of unions, never a mean of
per-sample IoUs; a prediction is positive where its logit is > 0."""

from __future__ import annotations

import numpy as np


class IoUAccumulator:
    """Per-class integer intersection and union counts, accumulated batch by batch.

    ``update(logits, target)`` takes torch tensors (B, n, H, W) on any device; the counts stay
    int64 (a float sum would round beyond 2^24 cells, which a val split exceeds by far).
    """

    def __init__(self, classes):
        self.classes = tuple(classes)
        self.intersection = np.zeros(len(self.classes), np.int64)
        self.union = np.zeros(len(self.classes), np.int64)
        self.samples = 0

    def update(self, logits, target, weights=None) -> None:
        """Add a batch; ``weights`` (B,) of 0/1 drops padded samples from the counts."""
        pred = logits.detach() > 0
        true = target.detach() > 0.5
        if weights is not None:
            keep = weights.bool().view(-1, 1, 1, 1)
            pred, true = pred & keep, true & keep
            self.samples += int(weights.sum())
        else:
            self.samples += int(pred.shape[0])
        self.intersection += (pred & true).sum(dim=(0, 2, 3)).cpu().numpy().astype(np.int64)
        self.union += (pred | true).sum(dim=(0, 2, 3)).cpu().numpy().astype(np.int64)

    def add_counts(self, intersection, union, samples: int) -> None:
        """Add counts computed elsewhere (another rank, another condition row)."""
        self.intersection += np.asarray(intersection, np.int64)
        self.union += np.asarray(union, np.int64)
        self.samples += int(samples)

    def iou(self) -> dict:
        """``{class: intersection / union}``, None where the union is 0 (nothing predicted nor true)."""
        return {
            name: (float(i) / float(u) if u else None)
            for name, i, u in zip(self.classes, self.intersection.tolist(), self.union.tolist(), strict=True)
        }

    def mean_iou(self) -> float | None:
        """Mean over the classes with a defined IoU (None when none is)."""
        values = [v for v in self.iou().values() if v is not None]
        return float(np.mean(values)) if values else None

    def as_dict(self) -> dict:
        """``{class: {"intersection", "union", "iou"}}`` as the eval report writes it (spec §7)."""
        return {
            name: {"intersection": int(i), "union": int(u), "iou": (float(i) / float(u) if u else None)}
            for name, i, u in zip(self.classes, self.intersection.tolist(), self.union.tolist(), strict=True)
        }
