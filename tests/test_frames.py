"""laptnet_cli.frames on hand-made tables whose answers are worked out by hand (spec §2, §6)."""

import numpy as np
import pytest
from pyquaternion import Quaternion

from handmade import VERSION, make_dataset, set_ego_pose
from laptnet_cli.errors import LaptnetError
from laptnet_cli.frames import camera_geometry, global_from_grid, grid_from_cam
from laptnet_cli.nuscenes import NuScenesDataset
from laptnet_cli.preprocessing import ImagePreprocessing

SAMPLE = "scene-0001_k0"
LIDAR_T = (4000.0, 3000.0, 0.5)  # thousands of metres, as in real nuScenes maps
#: The LiDAR-time ego pose: heading 90 deg (facing global +y) with 10 deg pitch and 5 deg roll,
#: which the grid frame drops (spec §2).
LIDAR_Q = (Quaternion(axis=[0, 0, 1], degrees=90) * Quaternion(axis=[0, 1, 0], degrees=10)
           * Quaternion(axis=[1, 0, 0], degrees=5))
#: The camera-time ego pose: 2 m further along the heading (global +y) and turned 90 deg more.
CAM_T = (4000.0, 3002.0, 0.5)
CAM_Q = Quaternion(axis=[0, 0, 1], degrees=180)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = make_dataset(tmp_path_factory.mktemp("frames") / "data")
    set_ego_pose(root, "ep_scene-0001_lk0", LIDAR_T, LIDAR_Q.elements)
    set_ego_pose(root, "ep_scene-0001_k0_cam", CAM_T, CAM_Q.elements)
    return NuScenesDataset(root, VERSION, use_cache=False)


def test_global_from_grid_is_the_lidar_pose_reduced_to_its_heading(dataset):
    expect = np.array([[0.0, -1.0, 0.0, 4000.0], [1.0, 0.0, 0.0, 3000.0], [0.0, 0.0, 1.0, 0.5], [0.0, 0.0, 0.0, 1.0]])
    got = global_from_grid(dataset, SAMPLE)
    assert got.dtype == np.float64 and got.shape == (4, 4)
    np.testing.assert_allclose(got, expect, rtol=0, atol=1e-12)


def test_grid_from_cam_by_hand_with_ego_motion_and_pitch_roll(dataset):
    # In the grid frame (heading 90 deg at LIDAR_T, no pitch/roll), the camera-time ego sits at
    # (2, 0, 0) turned by +90 deg. CAM_FRONT is mounted at ego (1.5, 0, 1.5), optical axis along
    # ego +x, image x along ego -y, image y along ego -z (handmade.py's calibration). So in the grid:
    # origin (2, 0, 0) + Rz(90) (1.5, 0, 1.5) = (2, 1.5, 1.5); cam x -> +x, cam y -> -z, cam z -> +y.
    expect = np.array([[1.0, 0.0, 0.0, 2.0], [0.0, 0.0, 1.0, 1.5], [0.0, -1.0, 0.0, 1.5], [0.0, 0.0, 0.0, 1.0]])
    got = grid_from_cam(dataset, dataset.sample(SAMPLE), cameras=["CAM_FRONT"])
    assert got.dtype == np.float64 and got.shape == (1, 4, 4)
    np.testing.assert_allclose(got[0], expect, rtol=0, atol=1e-12)
    # A point 10 m down the optical axis lies 10 m to the grid's left of the camera.
    np.testing.assert_allclose(got[0] @ [0.0, 0.0, 10.0, 1.0], [2.0, 11.5, 1.5, 1.0], rtol=0, atol=1e-12)
    # A token works as well as a Sample.
    np.testing.assert_array_equal(grid_from_cam(dataset, SAMPLE, cameras=["CAM_FRONT"]), got)


def test_the_hand_case_tells_the_right_chain_from_the_wrong_ones(dataset):
    """The case is not degenerate: ignoring the ego motion (the paper's E_k alone) or keeping the
    LiDAR pose's pitch and roll gives other matrices."""
    got = grid_from_cam(dataset, SAMPLE, cameras=["CAM_FRONT"])[0]
    sd = dataset.channel_data(SAMPLE, "CAM_FRONT")
    ego_from_cam = sd.ego_from_sensor()
    assert np.abs(got - ego_from_cam).max() > 1.0
    full = np.eye(4)
    full[:3, :3], full[:3, 3] = LIDAR_Q.rotation_matrix, LIDAR_T
    kept_pitch_roll = np.linalg.inv(full) @ sd.global_from_ego() @ ego_from_cam
    assert np.abs(got - kept_pitch_roll).max() > 0.05


def test_grid_from_cam_agrees_with_camera_geometry(dataset):
    prep = ImagePreprocessing.lss_eval((800, 450))
    cam_from_global, _ = camera_geometry(dataset, dataset.sample(SAMPLE), prep, cameras=["CAM_FRONT"])
    chained = np.linalg.inv(global_from_grid(dataset, SAMPLE)) @ np.linalg.inv(cam_from_global[0])
    np.testing.assert_allclose(grid_from_cam(dataset, SAMPLE, cameras=["CAM_FRONT"])[0], chained, rtol=0, atol=1e-9)


def test_default_cameras_are_the_six_in_order_and_a_missing_one_is_named(dataset):
    with pytest.raises(LaptnetError, match=f"sample {SAMPLE} .* has no CAM_FRONT_LEFT key frame"):
        grid_from_cam(dataset, SAMPLE)


def test_six_cameras_of_the_synthetic_world(synth_root):
    from laptnet_cli.conventions import CAMERA_CHANNELS

    ds = NuScenesDataset(synth_root, "v1.0-synth")
    sample = ds.samples()[5]
    mats = grid_from_cam(ds, sample)
    assert mats.shape == (6, 4, 4) and mats.dtype == np.float64
    for k, channel in enumerate(CAMERA_CHANNELS):
        np.testing.assert_array_equal(mats[k], grid_from_cam(ds, sample, cameras=[channel])[0])
        np.testing.assert_allclose(mats[k, :3, :3] @ mats[k, :3, :3].T, np.eye(3), atol=1e-12)  # rigid
    # The cameras sit on the car: within a few metres of the grid origin, above the ground.
    assert (np.abs(mats[:, :2, 3]) < 5).all() and ((mats[:, 2, 3] > 0.5) & (mats[:, 2, 3] < 3)).all()


class _Poses:
    """A stand-in dataset: channel_data(token, LIDAR_TOP) -> an object with the ego pose."""

    def __init__(self, rotations, translations):
        from types import SimpleNamespace

        self._data = {f"s{k}": SimpleNamespace(ego_rotation=q, ego_translation=t)
                      for k, (q, t) in enumerate(zip(rotations, translations, strict=True))}

    def channel_data(self, token, channel):
        assert channel == "LIDAR_TOP"
        return self._data[token]


def test_global_from_grid_many_equals_each_sample_bit_for_bit(dataset, synth_root):
    """The batched grid frames (gen-gt) are the per-sample ones exactly: random poses with pitch and
    roll, unnormalised quaternions, headings near +-pi; the handmade and the synthetic datasets."""
    from laptnet_cli.frames import global_from_grid_many

    rng = np.random.default_rng(11)
    q = rng.normal(size=(300, 4)) * rng.uniform(0.5, 2.0, (300, 1))
    yaws = np.pi - np.abs(rng.normal(0, 1e-9, 20))
    q[:20] = np.stack([np.cos(yaws / 2), np.zeros(20), np.zeros(20), np.sin(yaws / 2)], axis=1)
    poses = _Poses(q, rng.uniform(-5000, 5000, (300, 3)))
    tokens = [f"s{k}" for k in range(300)]
    np.testing.assert_array_equal(global_from_grid_many(poses, tokens),
                                  np.stack([global_from_grid(poses, t) for t in tokens]))
    for ds in (dataset, NuScenesDataset(synth_root, "v1.0-synth")):
        tokens = [s.token for s in ds.samples()]
        np.testing.assert_array_equal(global_from_grid_many(ds, tokens),
                                      np.stack([global_from_grid(ds, t) for t in tokens]))
    assert global_from_grid_many(poses, []).shape == (0, 4, 4)
