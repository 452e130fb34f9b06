"""The nuScenes sensor rig: six cameras and LIDAR_TOP, with nuScenes-like calibration and timing.

Extrinsics follow the real rig (camera optical axes at 0, +-55, +-110 and 180 degrees of yaw,
LIDAR_TOP mounted with about -90 degrees of yaw so that lidar x = ego right, y = ego forward).
Each scene gets its own calibrated_sensor records with millimetre / tenth-of-a-degree jitter,
as real scenes do. Cameras fire a few milliseconds before the LiDAR key frame, each at its own
time, so their ego poses differ slightly from the LiDAR's (real nuScenes behaviour).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from laptnet_cli.conventions import CAMERA_CHANNELS, LIDAR_CHANNEL
from laptnet_cli.geometry import (
    quaternion_from_yaw,
    quaternion_multiply,
    rigid_transform,
    rotation_from_ypr,
    rotation_to_quaternion,
)

# channel: (translation in ego [m], yaw [deg], focal length at 1600 px width, ms before the lidar)
_CAMERA_SPECS = {
    "CAM_FRONT": ((1.70, 0.016, 1.511), 0.0, 1266.4, 37.0),
    "CAM_FRONT_RIGHT": ((1.55, -0.493, 1.495), -55.0, 1260.5, 29.0),
    "CAM_BACK_RIGHT": ((1.03, -0.484, 1.591), -110.0, 1259.7, 21.0),
    "CAM_BACK": ((0.03, 0.0, 1.579), 180.0, 809.2, 12.0),
    "CAM_BACK_LEFT": ((1.04, 0.483, 1.562), 110.0, 1256.7, 4.0),
    "CAM_FRONT_LEFT": ((1.52, 0.495, 1.509), 55.0, 1272.6, 45.0),
}
#: The cameras in the spec's order (conventions.CAMERA_CHANNELS): the order of the sensor table,
#: of the per-camera random streams and of the calibration draws.
CAMERAS = {ch: _CAMERA_SPECS[ch] for ch in CAMERA_CHANNELS}
LIDAR_TRANSLATION = (0.943, 0.0, 1.841)
LIDAR_YAW_DEG = -90.0
LIDAR_HZ = 20
SWEEPS_PER_KEYFRAME = 10  # 20 Hz lidar, 2 Hz key frames: 9 sweeps between key frames

# Optical frame -> ego for a camera looking along ego +x: cam x -> ego -y, cam y -> ego -z, z -> +x.
_CAM_TO_EGO_FORWARD = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


@dataclass
class Sensor:
    channel: str
    modality: str
    translation: np.ndarray  # (3,) sensor -> ego
    rotation: np.ndarray  # (4,) wxyz sensor -> ego
    intrinsic: np.ndarray | None  # (3, 3) for cameras at the written image size
    time_offset_us: int  # capture time relative to the LiDAR key frame (negative: before)

    @property
    def ego_from_sensor(self) -> np.ndarray:
        return rigid_transform(self.rotation, self.translation)


def make_rig(rng: np.random.Generator, image_size: tuple[int, int]) -> dict[str, Sensor]:
    """The seven sensors of one scene (calibration jittered by ``rng``) for ``image_size = (W, H)``."""
    width, height = image_size
    rig = {}
    for channel, (t, yaw_deg, focal, before_ms) in CAMERAS.items():
        yaw = np.deg2rad(yaw_deg + rng.normal(0, 0.3))
        pitch, roll = rng.normal(0, 0.004), rng.normal(0, 0.003)  # radians, about ego y and x
        rot = rotation_from_ypr(yaw, pitch, roll) @ _CAM_TO_EGO_FORWARD
        scale = width / 1600.0
        f = focal * scale * (1 + rng.normal(0, 0.002))
        cx = width / 2 + (16 + rng.normal(0, 8)) * scale  # real principal points sit a little off centre
        cy = height / 2 + (41 + rng.normal(0, 6)) * height / 900.0
        K = np.array([[f, 0, cx], [0, f, cy], [0, 0, 1.0]])
        rig[channel] = Sensor(
            channel, "camera", np.asarray(t) + rng.normal(0, 0.003, 3), rotation_to_quaternion(rot), K,
            -int(round(before_ms * 1000 + rng.normal(0, 300))),
        )
    yaw = np.deg2rad(LIDAR_YAW_DEG + rng.normal(0, 0.3))
    pitch, roll = rng.normal(0, 0.01), rng.normal(0, 0.01)
    q = quaternion_multiply(quaternion_from_yaw(yaw), rotation_to_quaternion(rotation_from_ypr(0.0, pitch, roll)))
    translation = np.asarray(LIDAR_TRANSLATION) + rng.normal(0, 0.003, 3)
    rig[LIDAR_CHANNEL] = Sensor(LIDAR_CHANNEL, "lidar", translation, q, None, 0)
    return rig
