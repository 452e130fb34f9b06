"""The per-sample frame chains, in float64 (spec §2, §4, §6): one place for every stage.

Frames of a sample (quaternions wxyz; ``calibrated_sensor``: sensor -> ego, ``ego_pose``: ego ->
global at that reading's own timestamp):

- the *grid* frame (spec §2): the ego pose of the sample's key-frame ``LIDAR_TOP`` reading with its
  rotation reduced to the heading (origin at the ego, x forward, y left, z up; no pitch or roll);
- a camera's frame (x right, y down, z forward) at the camera's own time: its key-frame
  sample_data's ego pose (full rotation) and its calibration.

::

    global_from_grid(dataset, token)                   (4, 4)     grid -> global
    global_from_grid_many(dataset, tokens)             (B, 4, 4)  the same, several samples
    camera_geometry(dataset, sample, preprocessing)    (C, 4, 4)  global -> camera, and K' (C, 3, 3)
    grid_from_cam(dataset, sample)                     (C, 4, 4)  camera -> grid
    grid_from_cam(dataset, sample, frames="lss")       (C, 4, 4)  camera -> LSS's ego frame (calibration alone)

Everything is composed in float64: global coordinates are thousands of metres, and float32
through the global frame moves far points by decimetres. Cameras default to CAMERA_CHANNELS,
in that order.
"""

from __future__ import annotations

import functools

import numpy as np

from laptnet_cli.conventions import CAMERA_CHANNELS, LIDAR_CHANNEL
from laptnet_cli.errors import LaptnetError
from laptnet_cli.geometry import heading_only, invert_transform, quaternion_to_rotation, rigid_transform


def global_from_grid(dataset, sample_token: str) -> np.ndarray:
    """4x4 grid frame -> global (spec §2): the LIDAR_TOP ego pose, its rotation reduced to the heading."""
    lidar = dataset.channel_data(sample_token, LIDAR_CHANNEL)
    return rigid_transform(heading_only(lidar.ego_rotation), lidar.ego_translation)


def global_from_grid_many(dataset, sample_tokens) -> np.ndarray:
    """(B, 4, 4): :func:`global_from_grid` of several samples at once, the same numpy operations
    on arrays (bit for bit the per-sample matrices; one call instead of B)."""
    poses = [dataset.channel_data(token, LIDAR_CHANNEL) for token in sample_tokens]
    mats = np.zeros((len(poses), 4, 4))
    if not poses:
        return mats
    rot = quaternion_to_rotation(np.stack([p.ego_rotation for p in poses]))
    half = np.arctan2(rot[:, 1, 0], rot[:, 0, 0]) / 2  # the heading (yaw_of_quaternion), halved
    heading = np.zeros((len(poses), 4))
    heading[:, 0], heading[:, 3] = np.cos(half), np.sin(half)  # quaternion_from_yaw
    mats[:, :3, :3] = quaternion_to_rotation(heading)
    mats[:, :3, 3] = np.stack([p.ego_translation for p in poses])
    mats[:, 3, 3] = 1.0
    return mats


def camera_geometry(dataset, sample, preprocessing, cameras=None):
    """``cam_from_global`` (C, 4, 4) and K' (C, 3, 3) of a sample's cameras, float64.

    ``cam_from_global = inv(ego_from_cam) @ inv(global_from_ego@cam)``: the ego pose is the one of
    the camera's own sample_data (camera time), as in the devkit's ``map_pointcloud_to_image``.
    LaptnetError when a camera is missing or its image size differs from the preprocessing's.
    """
    cameras = CAMERA_CHANNELS if cameras is None else cameras
    mats, intrinsics = [], []
    for channel in cameras:
        sd = dataset.channel_data(sample.token, channel)
        check_image_size(sd, sample, preprocessing.image_size)
        if sd.camera_intrinsic is None:
            raise LaptnetError(f"sample_data {sd.token} ({channel}): calibrated_sensor has no camera_intrinsic")
        sensor_from_ego, intrinsic = _calibration(sd.sensor_rotation.tobytes(), sd.sensor_translation.tobytes(),
                                                  sd.camera_intrinsic.tobytes(), preprocessing)
        mats.append(sensor_from_ego @ invert_transform(sd.global_from_ego()))
        intrinsics.append(intrinsic)
    return np.stack(mats), np.stack(intrinsics)


@functools.lru_cache(maxsize=1024)
def _calibration(rotation: bytes, translation: bytes, intrinsic: bytes, preprocessing):
    """``inv(ego_from_cam)`` and K' of one camera calibration: computed once per calibration, not
    once per sample (the same functions, so the same bits). Read-only arrays."""
    ego_from_cam = rigid_transform(np.frombuffer(rotation), np.frombuffer(translation))
    sensor_from_ego = invert_transform(ego_from_cam)
    intrinsic = preprocessing.intrinsics(np.frombuffer(intrinsic).reshape(3, 3))
    sensor_from_ego.flags.writeable = False
    intrinsic.flags.writeable = False
    return sensor_from_ego, intrinsic


def check_image_size(sd, sample, image_size) -> None:
    """LaptnetError unless camera reading ``sd`` of ``sample`` has the preprocessing's ``image_size`` (W, H)."""
    if (sd.width, sd.height) != tuple(image_size):
        raise LaptnetError(
            f"sample_data {sd.token} ({sd.channel}, scene {sample.scene_name}): image is {sd.width} x {sd.height} "
            f"but the preprocessing is for {image_size[0]} x {image_size[1]}; all cameras must share one image size"
        )


def grid_from_cam(dataset, sample, cameras=None, frames: str = "laptnet") -> np.ndarray:
    """(C, 4, 4) camera -> grid frame of a sample's cameras (spec §6), float64.

    ``grid_from_cam = inv(global_from_grid) @ global_from_ego(camera time) @ ego_from_cam``: the
    grid frame of the key-frame LIDAR_TOP pose (heading only), the full ego pose of each camera's
    own key-frame sample_data, its calibration. So it holds the ego motion between the camera's
    and the LiDAR's timestamps and the pose's pitch and roll. ``sample``: a Sample or its token.
    LaptnetError when the sample has no LIDAR_TOP or one of the cameras.

    ``frames="lss"``: Lift-Splat-Shoot's placement, ``ego_from_cam`` alone (the calibrated sensor
    into the ego frame, read as the ego frame at LiDAR time): no ego motion between the camera's
    and the LiDAR's timestamps, no pitch or roll. A model trained that way (LSS's released ones)
    is evaluated with it (ModelConfig.frames), the ground truth staying spec §3's.
    """
    token = sample if isinstance(sample, str) else sample.token
    if frames == "lss":
        mats = [dataset.channel_data(token, channel).ego_from_sensor()
                for channel in (CAMERA_CHANNELS if cameras is None else cameras)]
        return np.stack(mats) if mats else np.zeros((0, 4, 4))
    if frames != "laptnet":
        raise ValueError(f"frames: expected 'laptnet' or 'lss', got {frames!r}")
    grid = global_from_grid(dataset, token)
    grid_rot_t, grid_origin = grid[:3, :3].T, grid[:3, 3]
    out = []
    for channel in CAMERA_CHANNELS if cameras is None else cameras:
        sd = dataset.channel_data(token, channel)
        global_from_ego = sd.global_from_ego()
        mat = np.eye(4)
        # inv(global_from_grid) @ global_from_ego, with the translations subtracted before the
        # rotation (thousands of metres apart, metres between them): R_g^T R_e, R_g^T (t_e - t_g).
        mat[:3, :3] = grid_rot_t @ global_from_ego[:3, :3]
        mat[:3, 3] = grid_rot_t @ (global_from_ego[:3, 3] - grid_origin)
        out.append(mat @ sd.ego_from_sensor())
    return np.stack(out) if out else np.zeros((0, 4, 4))
