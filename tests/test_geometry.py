"""Geometry against analytic cases and independent formulas (Rodrigues, explicit matrices)."""

import numpy as np
import pytest

from laptnet_cli import geometry as g


def rodrigues(axis, angle):
    """Rotation matrix about a unit axis, written independently of quaternions."""
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k


def quat_from_axis_angle(axis, angle):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    return np.concatenate([[np.cos(angle / 2)], np.sin(angle / 2) * axis])


def test_identity_and_quarter_turn_about_z():
    assert np.allclose(g.quaternion_to_rotation([1, 0, 0, 0]), np.eye(3))
    rot = g.quaternion_to_rotation([np.cos(np.pi / 4), 0, 0, np.sin(np.pi / 4)])
    assert np.allclose(rot @ [1, 0, 0], [0, 1, 0])
    assert np.allclose(rot @ [0, 1, 0], [-1, 0, 0])


def test_nuscenes_forward_camera_quaternion_maps_optical_axis_to_ego_forward():
    # nuscenes-format.md §3.1: q = [0.5, -0.5, 0.5, -0.5]: cam x -> ego -y, cam y -> ego -z, cam z -> ego +x
    rot = g.quaternion_to_rotation([0.5, -0.5, 0.5, -0.5])
    assert np.allclose(rot[:, 0], [0, -1, 0])
    assert np.allclose(rot[:, 1], [0, 0, -1])
    assert np.allclose(rot[:, 2], [1, 0, 0])


def test_random_quaternions_match_rodrigues_and_round_trip():
    rng = np.random.default_rng(0)
    for _ in range(50):
        axis, angle = rng.normal(size=3), rng.uniform(-np.pi, np.pi)
        q = quat_from_axis_angle(axis, angle)
        rot = g.quaternion_to_rotation(q)
        assert np.allclose(rot, rodrigues(axis, angle), atol=1e-12)
        assert np.isclose(np.linalg.det(rot), 1.0)
        back = g.rotation_to_quaternion(rot)
        assert np.allclose(back, q if q[0] >= 0 else -q, atol=1e-12)


def test_vectorised_over_leading_axes_and_unnormalised_input():
    rng = np.random.default_rng(1)
    qs = rng.normal(size=(4, 3, 4))
    rots = g.quaternion_to_rotation(qs)
    assert rots.shape == (4, 3, 3, 3)
    assert np.allclose(rots[2, 1], g.quaternion_to_rotation(qs[2, 1] / np.linalg.norm(qs[2, 1])))
    with pytest.raises(ValueError):
        g.quaternion_to_rotation([0, 0, 0, 0])


def test_multiply_is_composition_of_rotations():
    rng = np.random.default_rng(2)
    a = quat_from_axis_angle(rng.normal(size=3), 0.7)
    b = quat_from_axis_angle(rng.normal(size=3), -1.9)
    assert np.allclose(g.quaternion_to_rotation(g.quaternion_multiply(a, b)),
                       g.quaternion_to_rotation(a) @ g.quaternion_to_rotation(b))


def test_yaw_survives_pitch_and_roll():
    yaw = 2.5
    q = g.quaternion_multiply(g.quaternion_from_yaw(yaw), quat_from_axis_angle([0, 1, 0], 0.05))
    q = g.quaternion_multiply(q, quat_from_axis_angle([1, 0, 0], -0.03))
    assert np.isclose(g.yaw_of_quaternion(q), yaw, atol=1e-12)
    flat = g.heading_only(q)
    assert np.allclose(g.quaternion_to_rotation(flat), rodrigues([0, 0, 1], yaw))


def test_rigid_transform_compose_invert_and_apply():
    # ego at (10, 20, 0) heading +90 deg: a point 1 m ahead of the ego is at (10, 21) globally
    global_from_ego = g.rigid_transform(g.quaternion_from_yaw(np.pi / 2), [10, 20, 0])
    assert np.allclose(g.transform_points(global_from_ego, np.array([[1.0, 0, 0]])), [[10, 21, 0]])
    # sensor 2 m up, no rotation: sensor origin -> (10, 20, 2)
    ego_from_sensor = g.rigid_transform(np.eye(3), [0, 0, 2])
    chain = g.compose(global_from_ego, ego_from_sensor)
    assert np.allclose(g.transform_points(chain, np.zeros((1, 3))), [[10, 20, 2]])
    assert np.allclose(g.compose(g.invert_transform(chain), chain), np.eye(4), atol=1e-12)
    assert np.allclose(g.invert_transform(chain), np.linalg.inv(chain))


def test_float64_through_the_global_frame():
    # a point 1 mm from an ego thousands of metres from the origin keeps its millimetre
    far = g.rigid_transform(g.quaternion_from_yaw(0.3), [4123.456, 1789.012, 0])
    pts = np.array([[0.001, 0, 0]], dtype=np.float32)
    back = g.transform_points(g.invert_transform(far), g.transform_points(far, pts))
    assert back.dtype == np.float64
    assert np.allclose(back, [[0.001, 0, 0]], atol=1e-9)


def test_rotation_from_ypr_matches_rodrigues_composition():
    rng = np.random.default_rng(3)
    for _ in range(20):
        yaw, pitch, roll = rng.uniform(-np.pi, np.pi, 3)
        want = rodrigues([0, 0, 1], yaw) @ rodrigues([0, 1, 0], pitch) @ rodrigues([1, 0, 0], roll)
        assert np.allclose(g.rotation_from_ypr(yaw, pitch, roll), want, atol=1e-12)
    # pure yaw agrees with quaternion_from_yaw; a positive pitch lowers the nose (x towards -z)
    assert np.allclose(g.rotation_from_ypr(0.7, 0, 0), g.quaternion_to_rotation(g.quaternion_from_yaw(0.7)))
    assert g.rotation_from_ypr(0, 0.1, 0)[2, 0] < 0
