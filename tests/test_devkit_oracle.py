"""The synthetic dataset loads and works in the official nuscenes-devkit (the test oracle)."""

from __future__ import annotations

import numpy as np
import pytest

pytestmark = pytest.mark.oracle

nuscenes = pytest.importorskip("nuscenes", reason="the official nuscenes-devkit is not installed (pip install nuscenes-devkit)")


@pytest.fixture(scope="module")
def nusc(synth_root):
    from nuscenes.nuscenes import NuScenes

    return NuScenes("v1.0-synth", str(synth_root), verbose=False)


def test_tables_load_with_reverse_index(nusc):
    assert len(nusc.scene) == 3 and len(nusc.sample) == 12
    for sample in nusc.sample:
        assert set(sample["data"]) == {"CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_BACK_RIGHT", "CAM_BACK",
                                        "CAM_BACK_LEFT", "CAM_FRONT_LEFT", "LIDAR_TOP"}
        assert sample["anns"]
    assert all(ann["category_name"].split(".")[0] in ("vehicle", "human", "movable_object")
               for ann in nusc.sample_annotation)


def test_get_sample_data_camera_boxes_in_image(nusc):
    from nuscenes.utils.geometry_utils import view_points

    sample = nusc.sample[1]
    path, boxes, K = nusc.get_sample_data(sample["data"]["CAM_FRONT"])
    assert path.endswith(".jpg") and K.shape == (3, 3) and boxes
    for box in boxes:  # boxes are in the camera frame; some corner projects into the image
        corners = view_points(box.corners(), K, normalize=True)
        assert ((corners[0] >= 0) & (corners[0] < 400) & (corners[1] >= 0) & (corners[1] < 225)).any()


def test_lidar_from_file_and_multisweep(nusc):
    from nuscenes.utils.data_classes import LidarPointCloud

    sample = nusc.sample[2]
    sd = nusc.get("sample_data", sample["data"]["LIDAR_TOP"])
    pc = LidarPointCloud.from_file(nusc.get_sample_data_path(sd["token"]))
    assert pc.points.shape[0] == 4 and pc.points.shape[1] > 10_000
    all_pc, times = LidarPointCloud.from_file_multisweep(nusc, sample, "LIDAR_TOP", "LIDAR_TOP", nsweeps=10)
    assert all_pc.points.shape[1] > 8 * pc.points.shape[1]
    lags = np.unique(np.round(times, 3))
    assert len(lags) == 10 and 0.40 < lags.max() < 0.50  # ten 20 Hz sweeps back in time


def test_map_masks_near_the_ego(nusc, synth_root):
    from nuscenes.map_expansion.map_api import NuScenesMap

    for scene in nusc.scene:
        location = nusc.get("log", scene["log_token"])["location"]
        nmap = NuScenesMap(str(synth_root), location)
        sample = nusc.get("sample", scene["first_sample_token"])
        pose = nusc.get("ego_pose", nusc.get("sample_data", sample["data"]["LIDAR_TOP"])["ego_pose_token"])
        x, y = pose["translation"][:2]
        mask = nmap.get_map_mask((x, y, 100, 100), 0, ["drivable_area", "walkway", "ped_crossing"], (200, 200))
        assert mask.shape == (3, 200, 200)
        assert mask[0].mean() > 0.1 and mask[1].mean() > 0.03
        assert mask[0, 100, 100] == 1  # the ego stands on the drivable area
        assert nmap.is_record_in_patch("drivable_area", nmap.drivable_area[0]["token"], (x - 50, y - 50, x + 50, y + 50))


def test_map_pointcloud_to_image(nusc):
    from nuscenes.nuscenes import NuScenesExplorer

    sample = nusc.sample[5]
    points, coloring, im = NuScenesExplorer(nusc).map_pointcloud_to_image(sample["data"]["LIDAR_TOP"],
                                                                          sample["data"]["CAM_FRONT"])
    assert im.size == (400, 225) and points.shape[1] > 1000
