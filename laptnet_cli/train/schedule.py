"""The learning rate of each step (``--lr-schedule``): a function of the step and the run's length
only, so a resumed run takes exactly the rates an uninterrupted one did (nothing to checkpoint)."""

from __future__ import annotations

import math

#: The cosine schedule's linear warm-up: this fraction of the steps (at least one step).
WARMUP_FRACTION = 0.05


def lr_factor(schedule: str, step: int, total_steps: int) -> float:
    """The factor of ``--lr`` for the step that makes ``step + 1`` (0-based ``step`` of ``total_steps``).

    ``constant``: 1. ``cosine``: ``(step + 1) / W`` over the first W = max(1, round(0.05 * total))
    steps, then ``(1 + cos(pi * (step - W + 1) / (total - W + 1))) / 2``: 1 after the warm-up, falling
    to a small positive rate at the last step (never exactly 0: that step would be wasted).
    """
    if schedule == "constant":
        return 1.0
    if schedule != "cosine":
        raise ValueError(f"unknown lr schedule '{schedule}'")
    warmup = max(1, round(WARMUP_FRACTION * total_steps))
    if step < warmup:
        return (step + 1) / warmup
    span = max(1, total_steps - warmup + 1)
    return 0.5 * (1.0 + math.cos(math.pi * min(step - warmup + 1, span - 1) / span))
