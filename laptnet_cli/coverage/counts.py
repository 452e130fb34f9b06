"""What the LiDAR-aided lift reaches (spec §6): lifted feature cells per grid cell, and the GT cells they reach."""

from __future__ import annotations

import numpy as np


def lifted_counts(inputs: dict, factor: int, grid, zbound) -> np.ndarray:
    """uint16 (H, W): lifted feature cells per grid cell, from one sample's lift inputs."""
    import torch

    from laptnet_cli.model.lift import lidar_lift_indices

    depth = torch.from_numpy(inputs[f"depth_{factor}"])[None]  # (1, N, fH/d, fW/d)
    lift = lidar_lift_indices(
        depth,
        torch.from_numpy(inputs["inv_intrinsics"])[None],
        torch.from_numpy(inputs["grid_from_cam"])[None],
        factor,
        grid.xbound,
        grid.ybound,
        zbound,
    )
    counts = torch.bincount(lift.bev_index, minlength=grid.H * grid.W).numpy()
    return np.minimum(counts, np.iinfo(np.uint16).max).astype("<u2").reshape(grid.H, grid.W)


def zero_sums(n_cls: int, n_regions: int, factors) -> tuple:
    return np.zeros((n_cls, n_regions), np.int64), {d: np.zeros((n_cls, n_regions), np.int64) for d in factors}


def add_sums(sums: tuple, truth: np.ndarray, counts: dict, regions: np.ndarray) -> None:
    """Add one sample to ``sums`` = ``(positives (n, R), {d: reached (n, R)})``, int64.

    ``truth`` bool (n, H, W); ``counts`` ``{d: (H*W,)}``; ``regions`` int64 (R, H*W) of 0/1.
    positives[j, k]: GT cells of class j in region k; reached[d][j, k]: those whose count_<d> is > 0.
    The operands are int64: on bool operands einsum / matmul give a logical "any", not a count."""
    t = truth.reshape(len(truth), -1).astype(np.int64)  # (n, H*W)
    sums[0][...] += t @ regions.T
    for d, c in counts.items():
        sums[1][d][...] += (t * (np.asarray(c) > 0)) @ regions.T


def shard_sums(path, gt, factors, grid, regions) -> tuple:
    """The sums of :func:`add_sums` over a finished count shard (one kept from an earlier run)."""
    from laptnet_cli.shards import fixed_binary_values, read_parquet_columns

    table = read_parquet_columns(path, ["sample_token"] + [f"count_{d}" for d in factors])
    cells = grid.H * grid.W
    counts = {d: fixed_binary_values(table.column(f"count_{d}"), 2 * cells, path, f"count_{d}").view("<u2")
              for d in factors}
    sums = zero_sums(len(gt.classes), len(regions), factors)
    for r, token in enumerate(table.column("sample_token").to_pylist()):
        grids = gt.grids(token)
        add_sums(sums, np.stack([grids[c] for c in gt.classes]), {d: counts[d][r] for d in factors}, regions)
    return sums


def reached_manifest(classes, factors, positives, reached) -> dict:
    """The manifest's ``"reached"`` (spec §6): ``{class: {"<d>": fraction}}`` over the whole grid
    (column 0 of the sums); a class with no GT cell is left out."""
    return {
        c: {str(d): int(reached[d][j, 0]) / int(positives[j, 0]) for d in factors}
        for j, c in enumerate(classes)
        if positives[j, 0] > 0
    }
