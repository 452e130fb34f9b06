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
    proj = _projection_rows(mats, K)  # (C, 3, 4)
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


def _projection_rows(mats, K):
    """(C, 3, 4) rows giving K'[0].p_cam, K'[1].p_cam and z from a point: the same float64 product as
    :func:`project_points`."""
    return np.concatenate([K[:, :2, :] @ mats[:, :3, :], mats[:, 2:3, :]], axis=1)


#: Relative margin of the float32 cull: far above the float32 error of a 4-term dot product (plus
#: rounding of its inputs, ~1e-6 of the sum of the absolute terms) and of the float64 reference.
_CULL_REL = 1e-4
#: Beyond this a float32 product could overflow: such sweeps go through the float64 path alone.
_CULL_MAX = 1e30


def _down(value: float) -> np.float32:
    """The float32 at or below ``value``: a cull threshold rounded the safe way."""
    f = np.float32(value)
    return f if float(f) <= value else np.nextafter(f, np.float32(-np.inf))


def project_points_fast(points, cam_from_points, intrinsics, final_dim, min_depth: float = MIN_DEPTH) -> Projected:
    """:func:`project_points` with a conservative float32 cull first; the same points, cameras,
    pixels and depths (bit for bit), grouped by camera instead of by point.

    A float32 product gives each camera's (U, V, Z) = (K'[0].p, K'[1].p, p_cam z) for every point.
    With S the sum of the absolute terms of a dot product, both the float32 value and the float64
    value of :func:`project_points` lie within ~1e-6 S of the exact one, so a point the float64
    test keeps (Z > min_depth, 0 <= U/Z < fW, 0 <= V/Z < fH, i.e. 0 <= U and U < fW Z up to one
    rounding of the division) passes the same tests on the float32 values widened by
    ``_CULL_REL * S_max`` (S bounded per sweep from the largest coordinate). Only the survivors are
    then projected in float64, with the very operations of :func:`project_points`
    (the same einsum on the same operand layout, the same bias addition, then ``U / Z``), and the
    float64 test decides each of them.
    """
    pts = np.asarray(points)[:, :3].astype(np.float64, copy=False)
    mats = np.asarray(cam_from_points, dtype=np.float64).reshape(-1, 4, 4)
    K = np.asarray(intrinsics, dtype=np.float64).reshape(-1, 3, 3)
    if len(K) != len(mats):
        raise ValueError(f"{len(mats)} camera transforms but {len(K)} intrinsics")
    n_cams = len(mats)
    f_h, f_w = final_dim
    proj = _projection_rows(mats, K)  # (C, 3, 4) float64
    big = float(np.abs(pts).max()) if len(pts) else 0.0
    bound = big * np.abs(proj[:, :, :3]).sum(axis=2) + np.abs(proj[:, :, 3])  # (C, 3): max S per row
    if not (min_depth >= 0 and np.isfinite(bound).all() and bound.max(initial=0.0) < _CULL_MAX):
        p = project_points(pts, mats, K, final_dim, min_depth)
        order = np.argsort(p.cam, kind="stable")
        return Projected(p.cam[order], p.row[order], p.col[order], p.z[order])
    margin = (_CULL_REL * bound + 1e-30).astype(np.float32)
    cols32 = np.ascontiguousarray(pts.T, dtype=np.float32)  # (3, N): x, y, z rows
    uvz32 = proj[:, :, :3].reshape(-1, 3).astype(np.float32) @ cols32  # (3C, N)
    uvz32 += proj[:, :, 3].reshape(-1, 1).astype(np.float32)
    cams, rows, colss, zs = [], [], [], []
    for c in range(n_cams):
        u32, v32, z32 = uvz32[3 * c], uvz32[3 * c + 1], uvz32[3 * c + 2]
        m_u, m_v, m_z = (float(m) for m in margin[c])
        near = z32 > _down(min_depth - m_z)
        z_hi = z32 * np.float32(1 + _CULL_REL) + np.float32(m_z)  # >= the exact Z and above
        keep = near & (u32 >= _down(-m_u)) & (u32 < z_hi * np.float32(f_w) + np.float32(m_u))
        keep &= (v32 >= _down(-m_v)) & (v32 < z_hi * np.float32(f_h) + np.float32(m_v))
        idx = np.flatnonzero(keep)
        # The reference's own einsum (same operand layout: the reduction runs over contiguous
        # rows of the points and contiguous columns of the rows), whose per-point result does not
        # depend on the other points; then the same bias addition and divisions.
        uvz = np.einsum("ni,ij->nj", pts[idx], proj[c, :, :3].T) + proj[c, :, 3]
        uu, vv, zc = uvz[:, 0], uvz[:, 1], uvz[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            uu = uu / zc
            vv = vv / zc
        inside = (zc > min_depth) & (uu >= 0) & (uu < f_w) & (vv >= 0) & (vv < f_h)
        n = int(np.count_nonzero(inside))
        cams.append(np.full(n, c, dtype=np.int64))
        rows.append(vv[inside].astype(np.int64))
        colss.append(uu[inside].astype(np.int64))
        zs.append(zc[inside])
    if not n_cams:
        empty = np.zeros(0, dtype=np.int64)
        return Projected(empty, empty, empty, np.zeros(0))
    return Projected(np.concatenate(cams), np.concatenate(rows), np.concatenate(colss), np.concatenate(zs))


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


def depth_maps(sweeps, cam_from_global, intrinsics, final_dim, factors, min_depth: float = MIN_DEPTH, *,
               project=None):
    """Pooled depth maps of one sample for all cameras, from one or more LiDAR sweeps.

    ``sweeps``: iterable of ``(points (N, 3+), global_from_lidar 4x4)``, each in its own LiDAR
    frame; ``cam_from_global`` (C, 4, 4) is ``inv(ego_from_cam) @ inv(global_from_ego@cam)``.
    Returns ``({d: float16 (C, fH/d, fW/d)}, n_points (C,) int64)``, n_points counting every
    projected point (all sweeps) that landed in the image. ``project`` is the projection
    (default :func:`project_points_fast`; :func:`project_points` is the plain float64 reference).
    """
    project = project_points_fast if project is None else project
    cam_from_global = np.asarray(cam_from_global, dtype=np.float64).reshape(-1, 4, 4)
    n_cams = len(cam_from_global)
    parts = []
    for points, global_from_lidar in sweeps:
        cam_from_lidar = cam_from_global @ np.asarray(global_from_lidar, dtype=np.float64)
        parts.append(project(points, cam_from_lidar, intrinsics, final_dim, min_depth))
    if parts:
        proj = Projected.concatenate(parts)
    else:
        empty = np.zeros(0, dtype=np.int64)
        proj = Projected(empty, empty, empty, np.zeros(0))
    maps = pool_min_depth(proj, n_cams, final_dim, factors)
    return maps, np.bincount(proj.cam, minlength=n_cams).astype(np.int64)
