"""The numeric core of depth maps (spec §4): project LiDAR points, min-pool them per feature cell.

LAPTNet lifts each image feature to 3D with the depth of the closest LiDAR point in its feature
cell. For a downsample factor d that is ``delta[r, c] = min z`` over the points whose projection
(u, v) in the *preprocessed* image has ``floor(v/d) == r`` and ``floor(u/d) == c`` (0 where none):
the paper's closest-point depth image followed by a min-pool with kernel d. Since
``floor(floor(v)/d) == floor(v/d)``, both steps collapse into one segment-min over pooled cells,
computed for every camera of a sample at once (flat key ``(cam*Hd + r)*Wd + c``) with
``np.minimum.at``: no full-resolution image is built. (With numpy 2, ``np.minimum.at`` measured
15-80x faster than a lexsort segment-min for this step; see bench/bench_depth.py and
docs/precompute-depth.md.)

Arrays in, arrays out: no dataset, no files (the per-sample glue is :mod:`laptnet_cli.depth.sample`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: Points with camera depth z <= MIN_DEPTH metres are dropped (spec §4; recorded as lidar.min_depth).
MIN_DEPTH = 1.0


@dataclass(frozen=True)
class Projected:
    """Points that landed in some camera's preprocessed image: camera index, pixel row/col, depth."""

    cam: np.ndarray  # (M,) int64 camera index
    row: np.ndarray  # (M,) int64 floor(v), 0 <= row < fH
    col: np.ndarray  # (M,) int64 floor(u), 0 <= col < fW
    z: np.ndarray  # (M,) float64 camera depth (> min_depth)

    @staticmethod
    def concatenate(parts) -> Projected:
        parts = list(parts)
        return Projected(*(np.concatenate([getattr(p, f) for p in parts]) for f in ("cam", "row", "col", "z")))


def project_points(points, cam_from_points, intrinsics, final_dim, min_depth: float = MIN_DEPTH) -> Projected:
    """Project (N, 3+) points into C cameras at once; keep z > min_depth, 0 <= u < fW, 0 <= v < fH.

    ``cam_from_points`` (C, 4, 4) maps the points' frame into each camera frame (x right, y down,
    z forward); ``intrinsics`` (C, 3, 3) are the preprocessed K'. ``(u, v) = K' (x/z, y/z, 1)``;
    the point lies in pixel (floor(v), floor(u)). All in float64.
    """
    pts = np.asarray(points)[:, :3].astype(np.float64, copy=False)
    mats = np.asarray(cam_from_points, dtype=np.float64).reshape(-1, 4, 4)
    K = np.asarray(intrinsics, dtype=np.float64).reshape(-1, 3, 3)
    if len(K) != len(mats):
        raise ValueError(f"{len(mats)} camera transforms but {len(K)} intrinsics")
    f_h, f_w = final_dim
    # One (N, 3) @ (3, 3C) product gives, per camera, K'[0].p_cam, K'[1].p_cam and z = p_cam[2];
    # u = K'[0].p_cam / z is the spec's K' (x/z, y/z, 1) (K' is applied to the camera frame).
    proj = np.concatenate([K[:, :2, :] @ mats[:, :3, :], mats[:, 2:3, :]], axis=1)  # (C, 3, 4)
    # einsum, not matmul: a skinny product that multi-threaded BLAS makes slower and erratic.
    uvz = np.einsum("ni,ij->nj", pts, proj[:, :, :3].reshape(-1, 3).T) + proj[:, :, 3].reshape(-1)  # (N, 3C)
    uvz = uvz.reshape(len(pts), len(mats), 3)
    z = uvz[:, :, 2]
    with np.errstate(divide="ignore", invalid="ignore"):  # z <= 0 gives inf/nan: masked below
        u = uvz[:, :, 0] / z
        v = uvz[:, :, 1] / z
    inside = (z > min_depth) & (u >= 0) & (u < f_w) & (v >= 0) & (v < f_h)
    _, cam = np.nonzero(inside)  # row-major, the order of boolean indexing below
    return Projected(
        cam=cam.astype(np.int64),
        row=v[inside].astype(np.int64),  # truncation is floor here: v >= 0
        col=u[inside].astype(np.int64),
        z=z[inside],
    )


def pool_min_depth(projected: Projected, n_cams: int, final_dim, factors) -> dict[int, np.ndarray]:
    """Per factor d: float16 (n_cams, fH/d, fW/d) maps of the min depth per cell, 0 where empty."""
    f_h, f_w = final_dim
    out = {}
    for d in factors:
        h_d, w_d = f_h // d, f_w // d
        key = (projected.cam * h_d + projected.row // d) * w_d + projected.col // d
        flat = np.full(n_cams * h_d * w_d, np.inf)
        np.minimum.at(flat, key, projected.z)
        flat[np.isinf(flat)] = 0.0
        out[int(d)] = flat.reshape(n_cams, h_d, w_d).astype(np.float16)
    return out


def depth_maps(sweeps, cam_from_global, intrinsics, final_dim, factors, min_depth: float = MIN_DEPTH):
    """Pooled depth maps of one sample for all cameras, from one or more LiDAR sweeps.

    ``sweeps``: iterable of ``(points (N, 3+), global_from_lidar 4x4)``, each in its own LiDAR
    frame; ``cam_from_global`` (C, 4, 4) is ``inv(ego_from_cam) @ inv(global_from_ego@cam)``.
    Returns ``({d: float16 (C, fH/d, fW/d)}, n_points (C,) int64)``, n_points counting every
    projected point (all sweeps) that landed in the image.
    """
    cam_from_global = np.asarray(cam_from_global, dtype=np.float64).reshape(-1, 4, 4)
    n_cams = len(cam_from_global)
    parts = []
    for points, global_from_lidar in sweeps:
        cam_from_lidar = cam_from_global @ np.asarray(global_from_lidar, dtype=np.float64)
        parts.append(project_points(points, cam_from_lidar, intrinsics, final_dim, min_depth))
    if parts:
        proj = Projected.concatenate(parts)
    else:
        empty = np.zeros(0, dtype=np.int64)
        proj = Projected(empty, empty, empty, np.zeros(0))
    maps = pool_min_depth(proj, n_cams, final_dim, factors)
    return maps, np.bincount(proj.cam, minlength=n_cams).astype(np.int64)
