"""laptnet's reader against the official nuscenes-devkit on the synthetic dataset: both must see
the same samples, sensor readings, poses, calibrations, boxes, splits, map polygons and points."""

import numpy as np
import pytest

from laptnet_cli.nuscenes import NuScenesDataset, load_lidar_points
from oracles import require

pytestmark = pytest.mark.oracle
nuscenes = require("nuscenes")


@pytest.fixture(scope="module")
def both(synth_root):
    from nuscenes.nuscenes import NuScenes

    return NuScenesDataset(synth_root, "v1.0-synth"), NuScenes("v1.0-synth", str(synth_root), verbose=False)


def test_samples_and_their_readings_match_the_devkit(both):
    ds, nusc = both
    ours = {s.token: s for s in ds.samples()}
    assert set(ours) == {s["token"] for s in nusc.sample}
    for rec in nusc.sample:
        s = ours[rec["token"]]
        assert s.data == rec["data"]
        assert s.timestamp == rec["timestamp"]
        scene = nusc.get("scene", rec["scene_token"])
        assert s.scene_name == scene["name"] and s.scene_description == scene["description"]
        assert s.location == nusc.get("log", scene["log_token"])["location"]
        for channel, token in rec["data"].items():
            sd, ref = ds.sample_data(token), nusc.get("sample_data", token)
            pose = nusc.get("ego_pose", ref["ego_pose_token"])
            calib = nusc.get("calibrated_sensor", ref["calibrated_sensor_token"])
            assert sd.channel == ref["channel"] == channel and sd.filename == ref["filename"]
            assert np.array_equal(sd.ego_translation, pose["translation"])
            assert np.array_equal(sd.ego_rotation, pose["rotation"])
            assert np.array_equal(sd.sensor_translation, calib["translation"])
            assert np.array_equal(sd.sensor_rotation, calib["rotation"])
            if ref["sensor_modality"] == "camera":
                assert np.array_equal(sd.camera_intrinsic, calib["camera_intrinsic"])
                assert (sd.width, sd.height) == (ref["width"], ref["height"])


def test_ordering_is_scene_name_then_timestamp(both):
    ds, nusc = both
    expected = sorted(nusc.sample, key=lambda r: (nusc.get("scene", r["scene_token"])["name"], r["timestamp"]))
    assert [s.token for s in ds.samples()] == [r["token"] for r in expected]


def test_boxes_match_the_devkit(both):
    ds, nusc = both
    for rec in nusc.sample:
        boxes = ds.annotations(rec["token"])
        assert sorted(boxes.token) == sorted(rec["anns"])
        for i, token in enumerate(boxes.token):
            ann = nusc.get("sample_annotation", token)
            assert boxes.category[i] == ann["category_name"]
            assert np.array_equal(boxes.translation[i], ann["translation"])
            assert np.array_equal(boxes.size[i], ann["size"])
            assert np.array_equal(boxes.rotation[i], ann["rotation"])
            assert boxes.visibility[i] == (int(ann["visibility_token"]) if ann["visibility_token"] else 0)


def test_lidar_sweep_chain_and_points_match_the_devkit(both):
    from nuscenes.utils.data_classes import LidarPointCloud

    ds, nusc = both
    rec = nusc.sample[len(nusc.sample) // 2]
    token = rec["data"]["LIDAR_TOP"]
    for _ in range(3):
        ref = nusc.get("sample_data", token)
        pc = LidarPointCloud.from_file(str(ds.dataroot / ref["filename"]))
        ours = load_lidar_points(ds.dataroot / ds.sample_data(token).filename)
        assert np.array_equal(ours[:, :4].T, pc.points)
        assert ds.sample_data(token).prev == ref["prev"]
        token = ref["prev"] or token


def test_splits_match_splits_json_and_map_polygons_match_the_devkit(both):
    from nuscenes.map_expansion.map_api import NuScenesMap

    ds, nusc = both
    splits = __import__("json").loads((ds.version_dir / "splits.json").read_text())
    for scene in ds.scenes:
        assert scene.name in splits[scene.split]
    for location in ds.locations:
        nmap = NuScenesMap(str(ds.dataroot), location)
        m = ds.map(location)
        for layer in ("walkway", "ped_crossing", "carpark_area"):
            theirs = [nmap.extract_polygon(r["polygon_token"]) for r in getattr(nmap, layer)]
            ours = m.polygons(layer)
            assert len(ours) == len(theirs)
            assert all(a.equals(b) for a, b in zip(ours, theirs, strict=True))
        theirs = [nmap.extract_polygon(t) for r in nmap.drivable_area for t in r["polygon_tokens"]]
        ours = m.polygons("drivable_area")
        assert len(ours) == len(theirs) > 0  # a missing (or extra) polygon fails here, not silently in zip
        assert all(a.equals(b) for a, b in zip(ours, theirs, strict=True))
        assert any(len(p.interiors) for p in m.polygons("drivable_area"))
