"""LiDAR sweeps: validated ``.pcd.bin`` reading and the sweep chain used by depth maps (spec §4)."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from laptnet_cli.errors import LaptnetError
from laptnet_cli.geometry import compose

POINT_FIELDS = ("x", "y", "z", "intensity", "ring")
RECORD_BYTES = 4 * len(POINT_FIELDS)


def load_lidar_points(path) -> np.ndarray:
    """(N, 5) float32 x, y, z, intensity, ring in the sensor frame; LaptnetError if the file is bad.

    Read straight into the array (one copy from the page cache, none for byte order on a
    little-endian machine): the read is a fair share of precompute-depth's time per sample.
    """
    path = Path(path)
    try:
        f = open(path, "rb", buffering=0)  # unbuffered: readinto goes straight into the array
    except FileNotFoundError:
        raise LaptnetError(f"{path}: LiDAR file missing") from None
    except OSError as exc:
        raise LaptnetError(f"{path}: cannot read ({exc.strerror})") from None
    with f:
        try:
            size = os.fstat(f.fileno()).st_size
            if size == 0:
                raise LaptnetError(f"{path}: empty LiDAR file (0 bytes: no points; a sweep always has points, so the "
                                   "file is truncated or was never written)")
            if size % RECORD_BYTES:
                raise LaptnetError(
                    f"{path}: truncated or not a .pcd.bin ({size} bytes is not a multiple of {RECORD_BYTES}: float32 "
                    "x 5 per point)"
                )
            points = np.empty((size // RECORD_BYTES, len(POINT_FIELDS)), dtype="<f4")
            view, got = memoryview(points).cast("B"), 0
            while got < size:
                n = f.readinto(view[got:])
                if not n:
                    raise LaptnetError(f"{path}: truncated while reading ({got} of {size} bytes)")
                got += n
        except OSError as exc:
            raise LaptnetError(f"{path}: cannot read ({exc.strerror})") from None
    # max and min are NaN or infinite exactly when some value is (one pass each, no bool array)
    if not (np.isfinite(points.max(initial=0.0)) and np.isfinite(points.min(initial=0.0))):
        bad = int((~np.isfinite(points)).any(axis=1).sum())
        raise LaptnetError(f"{path}: {bad} points with non-finite values")
    return points.astype(np.float32, copy=False)  # native byte order (a copy only on big-endian machines)


def lidar_sweeps(dataset, lidar_sd_token: str, nsweeps: int = 1, min_distance: float = 0.0) -> list:
    """The key-frame sweep and the ``nsweeps - 1`` before it on the ``prev`` chain (the devkit's meaning).

    Returns ``[(points, global_from_lidar, sample_data), ...]``, key frame first: points (N, 5)
    float32 in that sweep's own LiDAR frame with points closer than ``min_distance`` (Euclidean, in
    that frame) dropped, and the float64 4x4 that moves them to the global frame at their own time.
    Fewer than ``nsweeps`` entries when the chain ends (start of a scene).
    """
    if nsweeps < 1:
        raise LaptnetError(f"--nsweeps: must be at least 1, got {nsweeps}")
    out = []
    token = lidar_sd_token
    while token and len(out) < nsweeps:
        if not dataset.has_sample_data(token):
            raise LaptnetError(
                f"{dataset.version_dir / 'sample_data.json'}: LIDAR_TOP prev chain of {lidar_sd_token} "
                f"references unknown sample_data {token}"
            )
        sd = dataset.sample_data(token)
        points = load_lidar_points(dataset.dataroot / sd.filename)
        if min_distance > 0:
            keep = np.linalg.norm(points[:, :3].astype(np.float64), axis=1) >= min_distance
            points = points[keep]
        out.append((points, compose(sd.global_from_ego(), sd.ego_from_sensor()), sd))
        token = sd.prev
    return out
