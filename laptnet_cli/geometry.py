"""Quaternions and rigid transforms in float64 numpy, vectorised over points.

Conventions (spec §2): quaternions are (w, x, y, z) and denote *active* rotations, as in
pyquaternion; a rigid transform is a 4x4 matrix ``[R t; 0 1]`` mapping points of a child frame
into a parent frame (``calibrated_sensor``: sensor -> ego, ``ego_pose``: ego -> global).
Everything is float64: global coordinates are thousands of metres and float32 would move far
points by decimetres.
"""

from __future__ import annotations

import math

import numpy as np


def quaternion_to_rotation(q) -> np.ndarray:
    """Rotation matrix of unit quaternion(s) ``q = (w, x, y, z)``; shape (..., 4) -> (..., 3, 3).

    The quaternion is normalised first, so slightly off-unit inputs (rounded JSON) are fine.
    """
    q = np.asarray(q, dtype=np.float64)
    if q.shape == (4,):
        # One quaternion (every pose and calibration): the array path's IEEE operations (the norm
        # is np.linalg.norm's own sqrt(add.reduce(q * q))) on Python floats, so the same bits,
        # without its per-call array overhead.
        norm = math.sqrt(float(np.add.reduce(q * q)))
        if norm == 0:
            raise ValueError("zero quaternion")
        w, x, y, z = (v / norm for v in q.tolist())
        return np.array([
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ])
    norm = np.linalg.norm(q, axis=-1, keepdims=True)
    if np.any(norm == 0):
        raise ValueError("zero quaternion")
    w, x, y, z = np.moveaxis(q / norm, -1, 0)
    xx, yy, zz, xy, xz, yz, wx, wy, wz = x * x, y * y, z * z, x * y, x * z, y * z, w * x, w * y, w * z
    rot = np.empty(q.shape[:-1] + (3, 3))
    rot[..., 0, 0], rot[..., 0, 1], rot[..., 0, 2] = 1 - 2 * (yy + zz), 2 * (xy - wz), 2 * (xz + wy)
    rot[..., 1, 0], rot[..., 1, 1], rot[..., 1, 2] = 2 * (xy + wz), 1 - 2 * (xx + zz), 2 * (yz - wx)
    rot[..., 2, 0], rot[..., 2, 1], rot[..., 2, 2] = 2 * (xz - wy), 2 * (yz + wx), 1 - 2 * (xx + yy)
    return rot


def rotation_to_quaternion(rot) -> np.ndarray:
    """Unit quaternion (w, x, y, z) with w >= 0 of a 3x3 rotation matrix (Shepperd's method)."""
    m = np.asarray(rot, dtype=np.float64)
    trace = m[0, 0] + m[1, 1] + m[2, 2]
    if trace > 0:
        s = 2.0 * np.sqrt(trace + 1.0)
        q = [0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = 2.0 * np.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        q = [(m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s]
    elif m[1, 1] > m[2, 2]:
        s = 2.0 * np.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        q = [(m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s]
    else:
        s = 2.0 * np.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        q = [(m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s]
    q = np.asarray(q)
    q /= np.linalg.norm(q)
    return -q if q[0] < 0 else q


def quaternion_from_yaw(yaw: float) -> np.ndarray:
    """Quaternion (w, x, y, z) of a rotation by ``yaw`` radians about +z."""
    return np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])


def rotation_from_ypr(yaw: float, pitch: float, roll: float) -> np.ndarray:
    """3x3 ``Rz(yaw) @ Ry(pitch) @ Rx(roll)``: intrinsic z-y'-x'' angles in radians, the
    vehicle convention (heading, then nose up/down about the new y, then roll about the new x)."""
    cy, sy, cp, sp, cr, sr = np.cos(yaw), np.sin(yaw), np.cos(pitch), np.sin(pitch), np.cos(roll), np.sin(roll)
    rz = np.array([[cy, -sy, 0.0], [sy, cy, 0.0], [0.0, 0.0, 1.0]])
    ry = np.array([[cp, 0.0, sp], [0.0, 1.0, 0.0], [-sp, 0.0, cp]])
    rx = np.array([[1.0, 0.0, 0.0], [0.0, cr, -sr], [0.0, sr, cr]])
    return rz @ ry @ rx


def quaternion_multiply(a, b) -> np.ndarray:
    """Hamilton product ``a * b`` (apply b first, then a), shape (..., 4)."""
    aw, ax, ay, az = np.moveaxis(np.asarray(a, dtype=np.float64), -1, 0)
    bw, bx, by, bz = np.moveaxis(np.asarray(b, dtype=np.float64), -1, 0)
    return np.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        axis=-1,
    )


def yaw_of_quaternion(q) -> np.ndarray:
    """Heading about the global z axis: the angle of the rotated x axis in the x-y plane.

    This is the devkit's ``quaternion_yaw``; it stays right for poses with pitch and roll.
    """
    rot = quaternion_to_rotation(q)
    return np.arctan2(rot[..., 1, 0], rot[..., 0, 0])


_EYE4 = np.eye(4)  # copied, never written: cheaper than np.eye per call


def rigid_transform(rotation, translation) -> np.ndarray:
    """4x4 matrix ``[R t; 0 1]`` from a 3x3 rotation (or a wxyz quaternion) and a translation."""
    rotation = np.asarray(rotation, dtype=np.float64)
    if rotation.shape == (4,):
        rotation = quaternion_to_rotation(rotation)
    mat = _EYE4.copy()
    mat[:3, :3] = rotation
    mat[:3, 3] = np.asarray(translation, dtype=np.float64)
    return mat


def invert_transform(mat) -> np.ndarray:
    """Inverse of a rigid 4x4 transform, ``[R^T  -R^T t; 0 1]`` (exact, no general inverse)."""
    mat = np.asarray(mat, dtype=np.float64)
    rot_t = mat[:3, :3].T
    inv = _EYE4.copy()
    inv[:3, :3] = rot_t
    inv[:3, 3] = -rot_t @ mat[:3, 3]
    return inv


def compose(*mats) -> np.ndarray:
    """Matrix product ``mats[0] @ mats[1] @ ...``: the last transform is applied first."""
    out = np.eye(4)
    for mat in mats:
        out = out @ np.asarray(mat, dtype=np.float64)
    return out


def transform_points(mat, points) -> np.ndarray:
    """Apply a 4x4 rigid transform to (N, 3) points (extra columns are ignored); float64 out."""
    mat = np.asarray(mat, dtype=np.float64)
    pts = np.asarray(points)[:, :3].astype(np.float64, copy=False)
    return pts @ mat[:3, :3].T + mat[:3, 3]


def heading_only(rotation_q) -> np.ndarray:
    """The quaternion reduced to its heading: the yaw-only rotation (spec §2 grid frame)."""
    return quaternion_from_yaw(float(yaw_of_quaternion(rotation_q)))
