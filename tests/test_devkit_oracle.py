"""The synthetic dataset loads and works in the official nuscenes-devkit (the test oracle)."""

from __future__ import annotations

import numpy as np
import pytest

from oracles import require

pytestmark = pytest.mark.oracle

nuscenes = require("nuscenes")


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


# -- an independent float64 chain from the JSON tables -----------------------------------------------
def _rot(q):
    """Rotation of a wxyz quaternion by pyquaternion (what the devkit uses), not laptnet's code."""
    from pyquaternion import Quaternion

    return Quaternion(np.asarray(q, float)).normalised.rotation_matrix


def _mat(rec):
    m = np.eye(4)
    m[:3, :3] = _rot(rec["rotation"])
    m[:3, 3] = rec["translation"]
    return m


@pytest.fixture(scope="module")
def tables(synth_root):
    import json

    names = ("sample_data", "ego_pose", "calibrated_sensor", "sample_annotation")
    vdir = synth_root / "v1.0-synth"
    return {n: {r["token"]: r for r in json.loads((vdir / f"{n}.json").read_text())} for n in names}


def _global_from_sensor(tables, sd_token):
    sd = tables["sample_data"][sd_token]
    calib = tables["calibrated_sensor"][sd["calibrated_sensor_token"]]
    return _mat(tables["ego_pose"][sd["ego_pose_token"]]) @ _mat(calib)


def test_get_sample_data_camera_boxes_match_an_independent_chain(nusc, tables):
    from nuscenes.utils.geometry_utils import BoxVisibility, view_points

    checked = in_image = 0
    for sample in nusc.sample[:6]:
        for ch in ("CAM_FRONT", "CAM_BACK_LEFT"):
            sd_tok = sample["data"][ch]
            path, boxes, K = nusc.get_sample_data(sd_tok, box_vis_level=BoxVisibility.NONE)
            cs = tables["calibrated_sensor"][tables["sample_data"][sd_tok]["calibrated_sensor_token"]]
            assert path.endswith(".jpg") and np.allclose(K, cs["camera_intrinsic"])
            assert sorted(b.token for b in boxes) == sorted(sample["anns"])
            cam_from_global = np.linalg.inv(_global_from_sensor(tables, sd_tok))
            for box in boxes:
                ann = tables["sample_annotation"][box.token]
                centre = cam_from_global[:3, :3] @ ann["translation"] + cam_from_global[:3, 3]
                assert np.allclose(box.center, centre, atol=1e-6, rtol=0)
                assert np.allclose(box.rotation_matrix, cam_from_global[:3, :3] @ _rot(ann["rotation"]), atol=1e-9)
                assert np.allclose(box.wlh, ann["size"])
                checked += 1
            _, visible, _ = nusc.get_sample_data(sd_tok, box_vis_level=BoxVisibility.ANY)
            for box in visible:  # the devkit's in-image boxes: some corner projects into the image
                corners = view_points(box.corners(), K, normalize=True)
                assert ((corners[0] >= 0) & (corners[0] < 400) & (corners[1] >= 0) & (corners[1] < 225)).any()
            in_image += len(visible)
    assert checked > 100 and in_image > 10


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
        assert nmap.is_record_in_patch("drivable_area", nmap.drivable_area[0]["token"],
                                       (x - 50, y - 50, x + 50, y + 50))


def test_map_pointcloud_to_image_matches_an_independent_projection(nusc, tables, synth_root):
    from nuscenes.nuscenes import NuScenesExplorer

    sample = nusc.sample[5]
    lid_tok, cam_tok = sample["data"]["LIDAR_TOP"], sample["data"]["CAM_FRONT"]
    points, coloring, im = NuScenesExplorer(nusc).map_pointcloud_to_image(lid_tok, cam_tok)
    assert im.size == (400, 225) and points.shape[1] > 1000
    # the same points through float64 matrices: lidar -> ego -> global -> ego(camera time) -> camera
    raw = np.fromfile(synth_root / tables["sample_data"][lid_tok]["filename"], dtype="<f4").reshape(-1, 5)
    m = np.linalg.inv(_global_from_sensor(tables, cam_tok)) @ _global_from_sensor(tables, lid_tok)
    cam = raw[:, :3].astype(np.float64) @ m[:3, :3].T + m[:3, 3]
    calib = tables["calibrated_sensor"][tables["sample_data"][cam_tok]["calibrated_sensor_token"]]
    K = np.array(calib["camera_intrinsic"])
    with np.errstate(divide="ignore", invalid="ignore"):
        u = (cam @ K[0]) / cam[:, 2]
        v = (cam @ K[1]) / cam[:, 2]
    keep = (cam[:, 2] > 1.0) & (u > 1) & (u < 399) & (v > 1) & (v < 224)  # the devkit's filter
    assert keep.sum() == points.shape[1]  # the devkit rounds to float32 on the way; none is borderline here
    assert np.abs(points[0] - u[keep]).max() < 0.03 and np.abs(points[1] - v[keep]).max() < 0.03
    assert np.abs(coloring - cam[keep, 2]).max() < 1e-3  # coloring = depth
