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


def reached_counts(n_classes: int, n_regions: int, factors) -> dict:
    """Per factor d an empty :class:`~laptnet_cli.iou.IoUCounts` (one row, the regions, the
    classes) of pred = ``count_<d> > 0`` and true = the GT: its ``inter`` is the GT cells reached, its
    ``positives`` the GT cells, int64 (exact over any number of samples)."""
    from laptnet_cli.iou import IoUCounts

    return {d: IoUCounts(1, n_regions, n_classes) for d in factors}


def add_sample(acc: dict, truth: np.ndarray, counts: dict, regions: np.ndarray) -> None:
    """Add one sample to ``acc`` (:func:`reached_counts`): ``truth`` bool (n, H, W), ``counts``
    ``{d: (H*W,) or (H, W)}``, ``regions`` bool (R, H, W), region 0 the whole grid."""
    true = np.asarray(truth, bool)[None]  # (1, n, H, W)
    for d, c in counts.items():
        reached = (np.asarray(c) > 0).reshape(1, 1, *true.shape[2:])
        acc[d].add(np.broadcast_to(reached, true.shape), true, regions=regions)


def merged(parts, n_classes: int, n_regions: int, factors) -> dict:
    """The sum of several :func:`reached_counts` (none: zero counts)."""
    total = reached_counts(n_classes, n_regions, factors)
    for part in parts:
        total = {d: total[d].merge(part[d]) for d in factors}
    return total


def positives_and_reached(acc: dict, factors) -> tuple:
    """``(positives (n, R), {d: reached (n, R)})``, int64: GT cells of class j in region k, and those
    of them whose ``count_<d>`` is > 0."""
    return acc[factors[0]].positives[0].T, {d: acc[d].inter[0].T for d in factors}


def shard_sums(path, gt, factors, grid, regions) -> tuple:
    """``(counts, samples)``: the :func:`reached_counts` of a finished count shard (one kept from an
    earlier run, or written by another job of an array), and its number of samples."""
    from laptnet_cli.coverage.format import read_count_shard

    tokens, counts = read_count_shard(path, factors, grid)
    acc = reached_counts(len(gt.classes), len(regions), factors)
    for r, token in enumerate(tokens):
        grids = gt.grids(token)
        add_sample(acc, np.stack([grids[c] for c in gt.classes]), {d: counts[d][r] for d in factors}, regions)
    return acc, len(tokens)


def reached_manifest(classes, factors, positives, reached) -> dict:
    """The manifest's ``"reached"`` (spec §6): ``{class: {"<d>": fraction}}`` over the whole grid
    (column 0 of the sums); a class with no GT cell is left out."""
    return {
        c: {str(d): int(reached[d][j, 0]) / int(positives[j, 0]) for d in factors}
        for j, c in enumerate(classes)
        if positives[j, 0] > 0
    }
