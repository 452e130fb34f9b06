"""LiDAR points of a sample in the grid frame (spec §7), what the pillar models see.

The sweeps are spec §4's (the key-frame ``LIDAR_TOP`` and ``nsweeps - 1`` before it on the
``prev`` chain, points nearer than ``min_distance`` in their own LiDAR frame dropped), each moved
by the chain of ``p_grid``: its LiDAR -> ego (its own time) -> global -> grid frame (§2), composed
in float64 with the translations subtracted before the rotation (global coordinates are
thousands of metres), then the whole-scene augmentation, then rounded to float32.

Only points the pillar encoder keeps are returned (:func:`laptnet_cli.model.pillars.pillar_index`
itself: spec §6's cell rule and zbound on the float32 coordinates): the rest would be dropped in
the model anyway, and a sweep is mostly outside a 100 m grid
or above it. The order is kept (key frame first, each sweep in its file's order), which is the
order the pillar cap keeps points by.
"""

from __future__ import annotations

import numpy as np

from laptnet_cli.conventions import LIDAR_CHANNEL

#: Columns of a sample's points: x, y, z in the grid frame (metres), intensity as in the file.
POINT_COLUMNS = ("x", "y", "z", "intensity")


def grid_from_global_pose(global_from_grid: np.ndarray, global_from_lidar: np.ndarray) -> np.ndarray:
    """``inv(global_from_grid) @ global_from_lidar`` (4, 4) float64: ``R_g^T R_l`` and ``R_g^T (t_l - t_g)``."""
    out = np.eye(4)
    rot_t = global_from_grid[:3, :3].T
    out[:3, :3] = rot_t @ global_from_lidar[:3, :3]
    out[:3, 3] = rot_t @ (global_from_lidar[:3, 3] - global_from_grid[:3, 3])
    return out


def grid_points(dataset, sample_token: str, nsweeps: int, min_distance: float, grid, zbound,
                bev_aug: np.ndarray | None = None) -> np.ndarray:
    """(P, 4) float32 x, y, z (grid frame, after ``bev_aug``), intensity: the sample's points in the
    grid and zbound. LaptnetError (naming the file) for a missing or corrupt LiDAR file."""
    import torch

    from laptnet_cli.frames import global_from_grid
    from laptnet_cli.model.pillars import pillar_index
    from laptnet_cli.nuscenes.lidar import lidar_sweeps

    lidar_sd = dataset.channel_data(sample_token, LIDAR_CHANNEL)
    to_global = global_from_grid(dataset, sample_token)
    parts = []
    for points, global_from_lidar, _ in lidar_sweeps(dataset, lidar_sd.token, nsweeps, min_distance):
        m = grid_from_global_pose(to_global, global_from_lidar)  # (4, 4) this sweep's LiDAR -> grid
        if bev_aug is not None:
            m = bev_aug @ m
        xyz = (points[:, :3].astype(np.float64) @ m[:3, :3].T + m[:3, 3]).astype(np.float32)  # (N, 3)
        keep, _, _ = pillar_index(torch.from_numpy(xyz), torch.zeros(len(xyz), dtype=torch.int64), grid.xbound,
                                  grid.ybound, zbound)
        keep = keep.numpy()
        parts.append(np.concatenate([xyz[keep], points[keep, 3:4]], axis=1))  # (N', 4)
    return np.ascontiguousarray(np.concatenate(parts), dtype=np.float32) if parts else np.zeros((0, 4), np.float32)
