"""LiDAR points of a sample in the grid frame (spec §7), what the pillar models see.

The sweeps are spec §4's (the key-frame ``LIDAR_TOP`` and ``nsweeps - 1`` before it on the
``prev`` chain, points nearer than ``min_distance`` in their own LiDAR frame dropped), each moved
by the chain of ``p_grid``: its LiDAR -> ego (its own time) -> global -> grid frame (§2), composed
in float64 with the translations subtracted before the rotation (global coordinates are
thousands of metres), then the whole-scene augmentation, then rounded to float32.

With ``point_features="xyzit"`` each point also carries its sweep's time lag, as the nuScenes devkit's
``LidarPointCloud.from_file_multisweep`` defines it: ``1e-6 * key_frame_timestamp - 1e-6 *
sweep_timestamp`` seconds (float64, then float32), 0 for the key frame, positive for older sweeps,
one value for every point of a sweep (mmdet3d's and BEVFusion's fifth point feature).

Only points the pillar encoder keeps are returned (:func:`laptnet_cli.model.pillars.pillar_index`
itself: spec §6's cell rule and zbound on the float32 coordinates): the rest would be dropped in
the model anyway, and a sweep is mostly outside a 100 m grid
or above it. The order is kept (key frame first, each sweep in its file's order), which is the
order the pillar cap keeps points by.
"""

from __future__ import annotations

import numpy as np

from laptnet_cli.conventions import LIDAR_CHANNEL, POINT_FEATURE_COLUMNS

#: Columns of a sample's points per ``point_features``: x, y, z in the grid frame (metres), intensity as in
#: the file, and (xyzit) the sweep's time lag in seconds.
POINT_COLUMNS = POINT_FEATURE_COLUMNS


def grid_from_global_pose(global_from_grid: np.ndarray, global_from_lidar: np.ndarray) -> np.ndarray:
    """``inv(global_from_grid) @ global_from_lidar`` (4, 4) float64: ``R_g^T R_l`` and ``R_g^T (t_l - t_g)``."""
    out = np.eye(4)
    rot_t = global_from_grid[:3, :3].T
    out[:3, :3] = rot_t @ global_from_lidar[:3, :3]
    out[:3, 3] = rot_t @ (global_from_lidar[:3, 3] - global_from_grid[:3, 3])
    return out


def grid_points(dataset, sample_token: str, nsweeps: int, min_distance: float, grid, zbound,
                bev_aug: np.ndarray | None = None, point_features: str = "xyzi") -> np.ndarray:
    """(P, 4) float32 x, y, z (grid frame, after ``bev_aug``), intensity: the sample's points in the
    grid and zbound; with ``point_features="xyzit"`` (P, 5), the sweep's time lag (s) as a fifth
    column. LaptnetError (naming the file) for a missing or corrupt LiDAR file."""
    import torch

    from laptnet_cli.frames import global_from_grid
    from laptnet_cli.model.pillars import pillar_index
    from laptnet_cli.nuscenes.lidar import lidar_sweeps

    width = len(POINT_COLUMNS[point_features])  # KeyError: a caller's bug (ModelConfig validates the setting)
    lidar_sd = dataset.channel_data(sample_token, LIDAR_CHANNEL)
    to_global = global_from_grid(dataset, sample_token)
    parts = []
    for points, global_from_lidar, sd in lidar_sweeps(dataset, lidar_sd.token, nsweeps, min_distance):
        m = grid_from_global_pose(to_global, global_from_lidar)  # (4, 4) this sweep's LiDAR -> grid
        if bev_aug is not None:
            m = bev_aug @ m
        xyz = (points[:, :3].astype(np.float64) @ m[:3, :3].T + m[:3, 3]).astype(np.float32)  # (N, 3)
        keep, _, _ = pillar_index(torch.from_numpy(xyz), torch.zeros(len(xyz), dtype=torch.int64), grid.xbound,
                                  grid.ybound, zbound)
        keep = keep.numpy()
        columns = [xyz[keep], points[keep, 3:4]]  # (N', 3), (N', 1)
        if width == 5:  # the devkit's time lag: float64 seconds, then float32 (N', 1)
            lag = 1e-6 * lidar_sd.timestamp - 1e-6 * sd.timestamp
            columns.append(np.full((int(keep.sum()), 1), lag, dtype=np.float64).astype(np.float32))
        parts.append(np.concatenate(columns, axis=1))  # (N', F)
    if not parts:
        return np.zeros((0, width), np.float32)
    return np.ascontiguousarray(np.concatenate(parts), dtype=np.float32)
