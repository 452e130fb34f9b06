"""Regions of the grid that IoU is also reported for: range bands of distance from the ego."""

from __future__ import annotations

import math

import numpy as np

from laptnet_cli.errors import LaptnetError


def parse_bands(text: str | None) -> list:
    """``"0,20,35,50"`` -> [(0, 20), (20, 35), (35, 50)] metres from the ego (Euclidean, cell centres)."""
    if not text:
        return []
    try:
        edges = [float(v) for v in text.replace(" ", "").split(",") if v]
    except ValueError:
        raise LaptnetError(
            f"--distance-bands: expected comma-separated metres such as 0,20,35,50, got '{text}'"
        ) from None
    if (
        len(edges) < 2
        or any(not math.isfinite(e) or e < 0 for e in edges)
        or any(b <= a for a, b in zip(edges, edges[1:], strict=False))
    ):
        raise LaptnetError(f"--distance-bands: need two or more increasing distances >= 0, got '{text}'")
    return list(zip(edges, edges[1:], strict=False))


def band_masks(grid, bands) -> np.ndarray:
    """bool (n_bands, H, W): cells whose centre's distance from the ego lies in [lo, hi)."""
    x, y = grid.cell_centres()
    dist = np.hypot(x[:, None], y[None, :])
    return np.stack([(dist >= lo) & (dist < hi) for lo, hi in bands]) if bands else np.zeros((0, grid.H, grid.W), bool)


def band_name(band) -> str:
    return f"{band[0]:g}-{band[1]:g}m"
