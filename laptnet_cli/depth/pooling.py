"""The numeric core of depth maps (spec §4): project LiDAR points, min-pool them per feature cell.

LAPTNet lifts each image feature to 3D with the depth of the closest LiDAR point in its feature
cell. For a downsample factor d that is ``delta[r, c] = min z`` over the points whose projection
(u, v) in the *preprocessed* image has ``floor(v/d) == r`` and ``floor(u/d) == c`` (0 where none):
the paper's closest-point depth image followed by a min-pool with kernel d. Since
``floor(floor(v)/d) == floor(v/d)``, both steps collapse into one segment-min over pooled cells,
computed for every camera of a sample at once (flat key ``(cam*Hd + r)*Wd + c``) with
``np.minimum.at``: no full-resolution image is built (with numpy 2 far faster than a lexsort
segment-min for this step: the figures in docs/precompute-depth.md, bench/bench_depth.py).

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

    The float64 reference (spec §4), whose result decides every boundary case: ``cam_from_points``
    (C, 4, 4) maps the points' frame into each camera frame (x right, y down, z forward);
    ``intrinsics`` (C, 3, 3) are the preprocessed K'. ``(u, v) = K' (x/z, y/z, 1)``, evaluated as
    :func:`exact_uvz` then ``u = U / z``; the point lies in pixel (floor(v), floor(u)).
    """
    pts = np.asarray(points)[:, :3].astype(np.float64, copy=False)
    mats = np.asarray(cam_from_points, dtype=np.float64).reshape(-1, 4, 4)
    K = np.asarray(intrinsics, dtype=np.float64).reshape(-1, 3, 3)
    if len(K) != len(mats):
        raise ValueError(f"{len(mats)} camera transforms but {len(K)} intrinsics")
    f_h, f_w = final_dim
    uvz = exact_uvz(pts, projection_rows(mats, K))  # (N, C, 3)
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


def projection_rows(mats, K) -> np.ndarray:
    """(C, 3, 4) rows giving (U, V, z) = (K'[0].p_cam, K'[1].p_cam, p_cam z) from a point's [x y z 1].

    ``u = U / z`` is the spec's K' (x/z, y/z, 1), K' being applied to the camera frame.
    """
    return np.concatenate([K[:, :2, :] @ mats[:, :3, :], mats[:, 2:3, :]], axis=1)


def exact_uvz(pts, rows) -> np.ndarray:
    """(N, C, 3) float64 (U, V, z) of (N, 3) float64 points for (C, 3, 4) projection rows.

    Written out as ``((x a0 + y a1) + z a2) + a3``, one rounding per operation and no fused
    multiply-add, so the result is the same on every machine and for every array layout (the fast
    path recomputes single points with it and must agree to the bit). It equals the ``einsum``
    this module used before on the machines we measured.
    """
    x, y, z = (pts[:, k, None, None] for k in range(3))
    with np.errstate(invalid="ignore", over="ignore"):  # non-finite points: masked by the callers' tests
        return ((x * rows[:, :, 0] + y * rows[:, :, 1]) + z * rows[:, :, 2]) + rows[:, :, 3]


#: Relative margin of the float32 cull: a float32 dot product of 4 terms (the bias included) errs
#: by at most ~4 * 2**-24 of the sum of its absolute terms, the float32 rounding of the
#: coefficients adds 2**-24, the float64 reference ~1e-15: 300x that bound.
_CULL_REL = 1e-4
#: Beyond this float32 products could overflow: such sweeps take the float64 reference.
_CULL_MAX = 1e30
#: Points per block of the float32 cull: one product for a whole nuScenes sweep (~35k points),
#: blocks only for larger clouds (bounded temporaries). On an AVX2 AMD EPYC with numpy's OpenBLAS
#: (one thread) one (24, 35k) product took 0.21 ms and nine (24, 4096) blocks 0.48 ms: OpenBLAS's
#: cost per call and per strided block outweighs the cache (the 4096 of 2026-12-17 was measured
#: ~20 % faster on an AVX-512 Xeon; here the whole projection is 1.10 ms vs 1.34 with 4096).
#: Products of this size are split over the cores by OpenBLAS (those of 4096 points were not):
#: callers set one BLAS thread (laptnet_cli.depth.blas), per run, not per call.
_CULL_CHUNK = 1 << 16


def _down(value: np.ndarray) -> np.ndarray:
    """The float32 at or below each float64 ``value`` (thresholds rounded the safe way)."""
    f = value.astype(np.float32)
    return np.where(f.astype(np.float64) > value, np.nextafter(f, np.float32(-np.inf)), f)


def project_points_fast(points, cam_from_points, intrinsics, final_dim, min_depth: float = MIN_DEPTH) -> Projected:
    """:func:`project_points` for float32 points (what ``.pcd.bin`` files hold): the same points,
    cameras, pixels and depths, bit for bit, ordered by camera instead of by point.

    1. A float32 cull: per camera the four planes ``U >= 0``, ``fW z - U > 0``, ``V >= 0``,
       ``fH z - V > 0`` through its centre, widened by ``_CULL_REL`` of the largest sum of
       absolute terms, so that no point the reference keeps is lost; one float32 product
       ``(4C, 4) @ (4, N)`` for all cameras (blocks of ``_CULL_CHUNK`` points for larger
       clouds). About one (point, camera) pair in ten survives. Run it on one BLAS thread
       (:func:`laptnet_cli.depth.blas.single_blas_thread` around a whole run, as
       precompute-depth does): OpenBLAS would split a product this size over every core.
    2. The survivors through :func:`exact_uvz`'s very operations in float64, camera by camera
       (its coefficients as (3, 1) columns: U, V and z in one pass), then the reference's tests
       on all of them at once.

    Other dtypes, and sweeps whose coordinates could overflow the float32 bound, take the reference.
    """
    cloud = np.asarray(points)
    mats = np.asarray(cam_from_points, dtype=np.float64).reshape(-1, 4, 4)
    K = np.asarray(intrinsics, dtype=np.float64).reshape(-1, 3, 3)
    if len(K) != len(mats):
        raise ValueError(f"{len(mats)} camera transforms but {len(K)} intrinsics")
    n_cams, (f_h, f_w) = len(mats), final_dim
    rows = projection_rows(mats, K)  # (C, 3, 4)
    n = len(cloud) if cloud.ndim == 2 else 0
    xyz1 = np.empty((4, n), dtype=np.float32)  # [x; y; z; 1]: the bias rides in the product
    if n:
        xyz1[:3] = cloud[:, :3].T
        xyz1[3] = 1.0
    big = max(float(xyz1[:3].max()), -float(xyz1[:3].min())) if n else 0.0  # the largest |coordinate|
    s_max = big * np.abs(rows[:, :, :3]).sum(axis=2) + np.abs(rows[:, :, 3])  # (C, 3) largest sum of |terms|
    if cloud.dtype != np.float32 or not n_cams or not (
            min_depth >= 0 and np.isfinite(s_max).all() and s_max.max(initial=0.0) < _CULL_MAX):
        p = project_points(cloud, mats, K, final_dim, min_depth)
        order = np.argsort(p.cam, kind="stable")
        return Projected(p.cam[order], p.row[order], p.col[order], p.z[order])

    # 1. cull: plane . [p 1] >= 0, with the plane's bias raised by the margin (and rounded up);
    # one product for a sweep, blocks of _CULL_CHUNK points beyond
    u_row, v_row, z_row = rows[:, 0], rows[:, 1], rows[:, 2]
    planes = np.stack([u_row, f_w * z_row - u_row, v_row, f_h * z_row - v_row], axis=1)  # (C, 4, 4)
    m_u = _CULL_REL * (s_max[:, 0] + f_w * s_max[:, 2])
    m_v = _CULL_REL * (s_max[:, 1] + f_h * s_max[:, 2])
    weights = planes.astype(np.float32)
    weights[:, :, 3] = -_down(-(planes[:, :, 3] + np.stack([m_u, m_u, m_v, m_v], axis=1)))
    weights = weights.reshape(-1, 4)  # (4C, 4)
    seen = np.empty((n_cams, n), dtype=bool)  # all four planes passed
    for start in range(0, n, _CULL_CHUNK):
        stop = min(start + _CULL_CHUNK, n)
        passed = weights @ xyz1[:, start:stop] >= 0  # (4C, chunk)
        np.logical_and.reduce(passed.reshape(n_cams, 4, stop - start), axis=1, out=seen[:, start:stop])
    flat = np.flatnonzero(seen)  # c * N + i: by camera, then point
    bounds = np.searchsorted(flat, np.arange(n_cams + 1) * n)  # camera c's survivors: flat[bounds[c]:bounds[c+1]]
    cam = flat // n

    # 2. the reference on the survivors: float64 coordinates; per camera its (3, 1) coefficient
    # columns times a coordinate row gives U, V, z at once, in exact_uvz's order of operations
    pts = np.take(xyz1[:3], flat - cam * n, axis=1).astype(np.float64)  # (3, M) x, y, z
    uvz = np.empty_like(pts)  # (3, M) U, V, z
    term = np.empty_like(pts)
    for c in range(n_cams):
        s, e = bounds[c], bounds[c + 1]
        if s == e:
            continue
        a, out, tmp = rows[c], uvz[:, s:e], term[:, s:e]  # (3, 4), (3, m), (3, m)
        np.multiply(a[:, 0:1], pts[0, s:e], out=out)  # x a0
        np.multiply(a[:, 1:2], pts[1, s:e], out=tmp)
        out += tmp  # + y a1
        np.multiply(a[:, 2:3], pts[2, s:e], out=tmp)
        out += tmp  # + z a2
        out += a[:, 3:4]  # + a3
    U, V, z = uvz
    with np.errstate(divide="ignore", invalid="ignore"):
        u, v = U / z, V / z
    inside = (z > min_depth) & (u >= 0) & (u < f_w) & (v >= 0) & (v < f_h)
    return Projected(cam[inside], v[inside].astype(np.int64), u[inside].astype(np.int64), z[inside])


def pool_min_depth(projected: Projected, n_cams: int, final_dim, factors) -> dict[int, np.ndarray]:
    """Per factor d: float16 (n_cams, fH/d, fW/d) maps of the min depth per cell, 0 where empty."""
    f_h, f_w = final_dim
    out = {}
    for d in (int(d) for d in factors):
        h_d, w_d = f_h // d, f_w // d
        if d & (d - 1) == 0:  # a power of two: a shift is the floor division here (rows, cols >= 0), and fast
            shift = d.bit_length() - 1
            key = (projected.cam * h_d + (projected.row >> shift)) * w_d + (projected.col >> shift)
        else:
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
    if len(parts) == 1:
        proj = parts[0]
    elif parts:
        proj = Projected.concatenate(parts)
    else:
        empty = np.zeros(0, dtype=np.int64)
        proj = Projected(empty, empty, empty, np.zeros(0))
    maps = pool_min_depth(proj, n_cams, final_dim, factors)
    return maps, sum(camera_counts(p.cam, n_cams) for p in parts) if parts else np.zeros(n_cams, dtype=np.int64)


def camera_counts(cam: np.ndarray, n_cams: int) -> np.ndarray:
    """int64 (n_cams,): points per camera; by binary search when ``cam`` is sorted (the fast path's
    order), which costs a fraction of ``np.bincount``."""
    if len(cam) and not (cam[1:] >= cam[:-1]).all():
        return np.bincount(cam, minlength=n_cams).astype(np.int64)
    return np.diff(np.searchsorted(cam, np.arange(n_cams + 1))).astype(np.int64)
