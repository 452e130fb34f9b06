"""One vectorised ray caster for the camera and the LiDAR: a ground plane plus yaw-only boxes.

Rays come as a 2-D grid (camera: pixel rows x columns; LiDAR: beams x azimuth steps) from one
origin. The ground z = 0 is intersected analytically. Boxes (buildings, poles, the parts of
actors) use the slab test, but each box only against the sub-window of the ray grid that can
see it: the bounding rectangle of its projected corners for a pinhole camera, its azimuth and
elevation range for the LiDAR. So the work is proportional to the rays that can hit, not
rays x boxes, and the same per-window slab test serves both sensors.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# Primitive kinds
BUILDING, POLE, ACTOR = 0, 1, 2


@dataclass
class Prims:
    """Yaw-only boxes in the global frame (structure of arrays)."""

    centre: np.ndarray  # (M, 3) float64
    half: np.ndarray  # (M, 3) half length (along yaw), half width, half height
    yaw: np.ndarray  # (M,)
    colour: np.ndarray  # (M, 3) RGB 0..1
    refl: np.ndarray  # (M,) LiDAR reflectivity
    kind: np.ndarray  # (M,) BUILDING / POLE / ACTOR
    obj: np.ndarray  # (M,) int: actor index for ACTOR parts, -2 for static structures

    def __len__(self):
        return len(self.yaw)

    def corners(self, idx=None) -> np.ndarray:
        """(M, 8, 3) global corners."""
        sl = slice(None) if idx is None else idx
        c, h, yaw = self.centre[sl], self.half[sl], self.yaw[sl]
        sx = np.array([1, 1, -1, -1, 1, 1, -1, -1.0])
        sy = np.array([1, -1, -1, 1, 1, -1, -1, 1.0])
        sz = np.array([1, 1, 1, 1, -1, -1, -1, -1.0])
        lx, ly, lz = h[:, :1] * sx, h[:, 1:2] * sy, h[:, 2:3] * sz
        cy, syw = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
        return np.stack([c[:, :1] + cy * lx - syw * ly, c[:, 1:2] + syw * lx + cy * ly, c[:, 2:3] + lz], -1)

    @staticmethod
    def concat(items: list[Prims]) -> Prims:
        return Prims(*[np.concatenate([getattr(p, f) for p in items]) for f in Prims.__dataclass_fields__])

    def near(self, origin, radius: float) -> np.ndarray:
        """Indices of the boxes whose footprint may come within ``radius`` (horizontal) of
        ``origin``: centre distance less the half diagonal (a cheap conservative cull)."""
        reach = (np.hypot(self.centre[:, 0] - origin[0], self.centre[:, 1] - origin[1])
                 - np.hypot(self.half[:, 0], self.half[:, 1]))
        return np.flatnonzero(reach < radius)


def ground_hit(origin: np.ndarray, dirs: np.ndarray, t_max: float) -> np.ndarray:
    """Ray parameter of the z = 0 plane (inf where the ray does not go down or hits beyond t_max),
    in the dtype of ``dirs`` (float32 camera rays, float64 LiDAR beams)."""
    dz = dirs[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(dz < -1e-9, -origin[2] / dz, np.inf)
    t[t > t_max] = np.inf
    return t.astype(dirs.dtype, copy=False)


def cast(origin: np.ndarray, dirs: np.ndarray, prims: Prims, windows, depth: np.ndarray):
    """Slab-test rays against boxes, each box only inside its window of the ray grid.

    origin (3,) float64; dirs (R, C, 3) unit directions (global); windows: iterable of
    (box index, r0, r1, c0, c1[, lower bound of the box's ray parameter]), best sorted near to
    far so that the bound culls occluded boxes; depth (R, C): the nearest hit so far (e.g. the ground), updated
    in place. Returns (depth, prim index (R, C) int32, -1 where no box is nearest, face (R, C)
    int8: 0..5 = -x, +x, -y, +y, -z, +z of the box frame).
    """
    R, C = depth.shape
    hit_prim = np.full((R, C), -1, dtype=np.int32)
    face = np.zeros((R, C), dtype=np.int8)
    for m, r0, r1, c0, c1, *bound in windows:
        if r1 <= r0 or c1 <= c0:
            continue
        if bound and depth[r0:r1, c0:c1].max() <= bound[0]:
            continue  # everything in the window is already nearer than the box can be
        d = dirs[r0:r1, c0:c1]
        ft = d.dtype.type
        cy, sy = ft(np.cos(prims.yaw[m])), ft(np.sin(prims.yaw[m]))
        o = origin - prims.centre[m]  # float64: global coordinates are large
        ox = ft(np.cos(prims.yaw[m]) * o[0] + np.sin(prims.yaw[m]) * o[1])
        oy = ft(-np.sin(prims.yaw[m]) * o[0] + np.cos(prims.yaw[m]) * o[1])
        oz = ft(o[2])
        dx = cy * d[..., 0] + sy * d[..., 1]
        dy = -sy * d[..., 0] + cy * d[..., 1]
        dz = d[..., 2]
        hx, hy, hz = (ft(v) for v in prims.half[m])
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            near, far = None, None
            axes_near = []
            for oc, dc, hc in ((ox, dx, hx), (oy, dy, hy), (oz, dz, hz)):
                dc = np.where(dc == 0, ft(1e-12), dc)
                inv = ft(1.0) / dc
                t1 = (-hc - oc) * inv
                t2 = (hc - oc) * inv
                tn, tf = np.minimum(t1, t2), np.maximum(t1, t2)
                axes_near.append(tn)
                near = tn if near is None else np.maximum(near, tn)
                far = tf if far is None else np.minimum(far, tf)
        sub_depth = depth[r0:r1, c0:c1]
        hit = (near <= far) & (near > 1e-3) & (near < sub_depth)
        if not hit.any():
            continue
        axis = np.argmax(np.stack(axes_near, 0), axis=0)  # the slab entered last is the face hit
        dcomp = np.choose(axis, (dx, dy, dz))
        f = (2 * axis + (dcomp < 0)).astype(np.int8)  # entering through +side when moving along -axis
        sub_depth[hit] = near[hit]
        hit_prim[r0:r1, c0:c1][hit] = m
        face[r0:r1, c0:c1][hit] = f[hit]
    return depth, hit_prim, face


FACE_NORMALS = np.array([[-1, 0, 0], [1, 0, 0], [0, -1, 0], [0, 1, 0], [0, 0, -1], [0, 0, 1.0]])


def world_normals(prims: Prims, prim_idx: np.ndarray, face: np.ndarray) -> np.ndarray:
    """Global unit normals (..., 3) of the faces hit (prim_idx >= 0)."""
    n = FACE_NORMALS[face]
    yaw = prims.yaw[np.maximum(prim_idx, 0)]
    c, s = np.cos(yaw), np.sin(yaw)
    return np.stack([c * n[..., 0] - s * n[..., 1], s * n[..., 0] + c * n[..., 1], n[..., 2]], -1)


# -- windows ------------------------------------------------------------------------------------
# The 12 edges of a box as corner pairs (corner order of Prims.corners).
_EDGES = np.array([[0, 1], [1, 2], [2, 3], [3, 0], [4, 5], [5, 6], [6, 7], [7, 4], [0, 4], [1, 5], [2, 6], [3, 7]])

def pinhole_windows(prims: Prims, idx: np.ndarray, sensor_from_global: np.ndarray, K: np.ndarray,
                    shape: tuple[int, int], near: float = 0.05):
    """Pixel windows (rows, cols of an image of ``shape``) of boxes ``idx`` seen by a pinhole camera.

    A box wholly behind the camera is skipped; one that straddles the image plane gets the whole
    image (rare: a box beside the camera). Rays must have camera-frame z = 1, so that the ray
    parameter is the camera depth and the nearest corner depth bounds it; windows come near first.
    """
    H, W = shape
    if len(idx) == 0:
        return []
    corners = prims.corners(idx)  # (n, 8, 3)
    cam = corners @ sensor_from_global[:3, :3].T + sensor_from_global[:3, 3]
    z = cam[..., 2]
    # Clip at the near plane: keep the corners in front plus the points where box edges cross it,
    # so a box beside the camera gets the exact window of its visible part.
    ea, eb = _EDGES[:, 0], _EDGES[:, 1]
    za, zb = z[:, ea], z[:, eb]
    crosses = (za > near) != (zb > near)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(crosses, (near - za) / (zb - za), 0.0)
    cut = cam[:, ea] + t[..., None] * (cam[:, eb] - cam[:, ea])
    cut[..., 2] = near
    pts = np.concatenate([cam, cut], axis=1)
    valid = np.concatenate([z > near, crosses], axis=1)
    pz = np.where(valid, pts[..., 2], 1.0)
    u = (K[0, 0] * pts[..., 0] + K[0, 1] * pts[..., 1]) / pz + K[0, 2]
    v = (K[1, 1] * pts[..., 1]) / pz + K[1, 2]
    any_front = valid.any(axis=1)
    umin, umax = np.where(valid, u, np.inf).min(1), np.where(valid, u, -np.inf).max(1)
    vmin, vmax = np.where(valid, v, np.inf).min(1), np.where(valid, v, -np.inf).max(1)
    out = []
    with np.errstate(invalid="ignore"):
        c0 = np.clip(np.nan_to_num(np.floor(umin - 1.5), posinf=W, neginf=0), 0, W).astype(int)
        c1 = np.clip(np.nan_to_num(np.ceil(umax + 1.5), posinf=W, neginf=0), 0, W).astype(int)
        r0 = np.clip(np.nan_to_num(np.floor(vmin - 1.5), posinf=H, neginf=0), 0, H).astype(int)
        r1 = np.clip(np.nan_to_num(np.ceil(vmax + 1.5), posinf=H, neginf=0), 0, H).astype(int)
    zmin = np.maximum(z.min(axis=1), 0.0)  # the box's nearest camera depth: a bound for culling
    keep = np.flatnonzero(any_front & (c1 > c0) & (r1 > r0))
    for k in keep[np.argsort(zmin[keep], kind="stable")]:
        out.append((int(idx[k]), r0[k], r1[k], c0[k], c1[k], zmin[k]))
    return out


def spherical_windows(prims: Prims, idx: np.ndarray, sensor_from_global: np.ndarray, elevations: np.ndarray,
                      az0: float, daz: float, n_az: int):
    """Ray-grid windows (beam rows x azimuth columns) of boxes for a spinning LiDAR.

    Azimuth a = atan2(y, x) in the sensor frame; column k has a = az0 + k * daz. The azimuth
    extent of a convex footprint is set by its corners; the elevation bound uses the nearest
    horizontal distance to the box, which is conservative. Windows wrapping past az0 + 2 pi are
    split in two.
    """
    if len(idx) == 0:
        return []
    corners = prims.corners(idx)
    loc = corners @ sensor_from_global[:3, :3].T + sensor_from_global[:3, 3]
    centre = prims.centre[idx] @ sensor_from_global[:3, :3].T + sensor_from_global[:3, 3]
    ac = np.arctan2(centre[:, 1], centre[:, 0])
    rel = np.angle(np.exp(1j * (np.arctan2(loc[..., 1], loc[..., 0]) - ac[:, None])))
    a_lo, a_hi = ac + rel.min(1), ac + rel.max(1)
    radius = np.hypot(prims.half[idx, 0], prims.half[idx, 1]) + 0.1
    rho_c = np.hypot(centre[:, 0], centre[:, 1])
    rho_min = np.maximum(rho_c - radius, 0.05)
    rho_max = rho_c + radius
    zmin, zmax = loc[..., 2].min(1), loc[..., 2].max(1)
    e_lo = np.minimum(np.arctan2(zmin, rho_min), np.arctan2(zmin, rho_max))
    e_hi = np.maximum(np.arctan2(zmax, rho_min), np.arctan2(zmax, rho_max))
    r0 = np.searchsorted(elevations, e_lo - 1e-4) - 1
    r1 = np.searchsorted(elevations, e_hi + 1e-4) + 1
    r0, r1 = np.clip(r0, 0, len(elevations)), np.clip(r1, 0, len(elevations))
    k0 = np.floor((a_lo - az0) / daz).astype(int) - 1
    k1 = np.ceil((a_hi - az0) / daz).astype(int) + 2
    inside = rho_c <= radius  # the sensor is (almost) above the box: test every azimuth
    out = []
    for n in np.flatnonzero(r1 > r0):
        m = int(idx[n])
        if inside[n] or k1[n] - k0[n] >= n_az:
            out.append((m, r0[n], r1[n], 0, n_az))
            continue
        a, b = k0[n] % n_az, (k0[n] % n_az) + (k1[n] - k0[n])
        if b <= n_az:
            out.append((m, r0[n], r1[n], a, b))
        else:
            out.append((m, r0[n], r1[n], a, n_az))
            out.append((m, r0[n], r1[n], 0, b - n_az))
    return out
