"""The depth maps of one sample of a dataset (spec §4): which LiDAR points, which cameras.

Frames (:mod:`laptnet_cli.frames`): each LiDAR point goes LiDAR -> ego (LiDAR time) -> global ->
ego (camera time, the camera sample_data's own ego_pose) -> camera, composed in float64.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from laptnet_cli.conventions import LIDAR_CHANNEL
from laptnet_cli.depth.pooling import MIN_DEPTH, depth_maps
from laptnet_cli.errors import LaptnetError
from laptnet_cli.frames import camera_geometry
from laptnet_cli.nuscenes import lidar_sweeps


@dataclass(frozen=True)
class LidarSettings:
    """Which points feed a depth map (spec §4), recorded as the manifest's ``lidar`` block."""

    nsweeps: int = 1
    min_distance: float = 0.0
    min_depth: float = MIN_DEPTH

    def __post_init__(self):
        if isinstance(self.nsweeps, bool) or int(self.nsweeps) != self.nsweeps or self.nsweeps < 1:
            raise LaptnetError(f"--nsweeps: must be a whole number >= 1, got {self.nsweeps}")
        if not (np.isfinite(self.min_distance) and self.min_distance >= 0):
            raise LaptnetError(f"--min-distance: must be a finite number >= 0, got {self.min_distance}")
        object.__setattr__(self, "nsweeps", int(self.nsweeps))
        object.__setattr__(self, "min_distance", float(self.min_distance))
        object.__setattr__(self, "min_depth", float(self.min_depth))

    def to_dict(self) -> dict:
        return {"nsweeps": self.nsweeps, "min_distance": self.min_distance, "min_depth": self.min_depth}


def sample_depth(dataset, sample, preprocessing, factors, lidar: LidarSettings):
    """``({d: float16 (6, fH/d, fW/d)}, n_points (6,))`` for one sample of a NuScenesDataset."""
    lidar_sd = dataset.channel_data(sample.token, LIDAR_CHANNEL)
    sweeps = lidar_sweeps(dataset, lidar_sd.token, lidar.nsweeps, lidar.min_distance)
    cam_from_global, intrinsics = camera_geometry(dataset, sample, preprocessing)
    return depth_maps(
        [(points, global_from_lidar) for points, global_from_lidar, _ in sweeps],
        cam_from_global, intrinsics, preprocessing.final_dim, factors, lidar.min_depth,
    )


def lidar_files(dataset, sample, nsweeps: int) -> list:
    """Paths of the LiDAR files :func:`sample_depth` reads for ``sample`` (key frame and the
    sweeps before it, as far as the index has them); for read-ahead, so never an error."""
    token = sample.data.get(LIDAR_CHANNEL)
    out = []
    while token and len(out) < nsweeps and dataset.has_sample_data(token):
        sd = dataset.sample_data(token)
        out.append(dataset.dataroot / sd.filename)
        token = sd.prev
    return out
