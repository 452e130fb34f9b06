"""The nuScenes-format reader against the hand-made tables of tests/handmade.py."""

import json
import subprocess
import sys
import time

import numpy as np
import pytest

from handmade import VERSION, make_dataset
from laptnet_cli.errors import LaptnetError
from laptnet_cli.nuscenes import NuScenesDataset, lidar_sweeps, load_lidar_points


@pytest.fixture()
def root(tmp_path):
    return make_dataset(tmp_path / "data")


def write_points(path, points):
    path.parent.mkdir(parents=True, exist_ok=True)
    np.asarray(points, dtype="<f4").tofile(path)


def test_scenes_samples_order_and_splits(root):
    t0 = time.perf_counter()
    ds = NuScenesDataset(root, VERSION)
    elapsed = time.perf_counter() - t0
    assert [s.name for s in ds.scenes] == ["scene-0001", "scene-0002"]
    # official lists apply when there is no splits.json: both scenes are in nuScenes 'train'
    assert [s.split for s in ds.scenes] == ["train", "train"]
    assert [s.token for s in ds.samples()] == ["scene-0001_k0", "scene-0001_k1", "scene-0002_k0", "scene-0002_k1"]
    assert ds.samples(["val"]) == []
    with pytest.raises(LaptnetError, match="unknown split 'mini_val'"):
        ds.samples(["mini_val"])
    s = ds.sample("scene-0002_k0")
    assert s.scene_description == "Night, rain, parking lot" and s.location == "singapore-onenorth"
    # the time of this load: within the constructor call, and not from a cache (none existed)
    assert 0 < ds.load_seconds <= elapsed and not ds.from_cache


def test_splits_json_first_list_wins_and_mini_versions(tmp_path):
    root = make_dataset(tmp_path / "a", splits={"val": ["scene-0002"], "train": ["scene-0002", "scene-0001"]})
    ds = NuScenesDataset(root, VERSION)
    assert {s.name: s.split for s in ds.scenes} == {"scene-0001": "train", "scene-0002": "val"}
    assert [s.token for s in ds.samples(["val"])] == ["scene-0002_k0", "scene-0002_k1"]
    mini = NuScenesDataset(make_dataset(tmp_path / "b", version="v1.0-mini"), "v1.0-mini")
    # neither handmade scene is in mini_train / mini_val
    assert [s.split for s in mini.scenes] == ["", ""]
    assert mini.split_names == ["mini_train", "mini_val"]


def test_sample_data_index_keeps_key_frames_and_lidar_chain_only(root):
    ds = NuScenesDataset(root, VERSION)
    s = ds.sample("scene-0001_k1")
    assert s.data == {"LIDAR_TOP": "scene-0001_lk1", "CAM_FRONT": "scene-0001_k1_cam"}
    assert ds.has_sample_data("scene-0001_lsweep")  # LIDAR_TOP sweep kept for --nsweeps
    assert not ds.has_sample_data("scene-0001_camsweep")  # camera sweeps dropped
    cam = ds.sample_data("scene-0001_k1_cam")
    assert cam.channel == "CAM_FRONT" and cam.modality == "camera" and (cam.width, cam.height) == (800, 450)
    assert np.allclose(cam.camera_intrinsic, [[800, 0, 400], [0, 800, 225], [0, 0, 1]])
    assert np.allclose(cam.ego_translation, [502.1, 200, 0])
    lidar = ds.sample_data("scene-0001_lk0")
    assert lidar.camera_intrinsic is None and lidar.next == "scene-0001_lsweep"
    # lidar at (1, 0, 2) on an ego at (500, 200, 0) with no rotation
    assert np.allclose((lidar.global_from_ego() @ lidar.ego_from_sensor())[:3, 3], [501, 200, 2])


def test_annotations_as_columns(root):
    ds = NuScenesDataset(root, VERSION)
    boxes = ds.annotations("scene-0001_k0")
    assert boxes.token == ["a_car", "a_ped"]
    assert boxes.category == ["vehicle.car", "human.pedestrian.adult"]
    assert boxes.visibility.tolist() == [4, 0]  # '' counts as 0
    assert np.allclose(boxes.size[0], [2, 4, 1.5])
    assert len(ds.annotations("scene-0001_k1")) == 0
    # box_columns: the same boxes as arrays, categories as indices into category_names
    translation, size, rotation, visibility, category = ds.box_columns("scene-0001_k0")
    for ours, theirs in ((translation, boxes.translation), (size, boxes.size), (rotation, boxes.rotation),
                         (visibility, boxes.visibility)):
        assert ours.tobytes() == theirs.tobytes()
    assert [ds.category_names()[k] for k in category] == boxes.category
    assert all(len(c) == 0 for c in ds.box_columns("scene-0001_k1"))


def test_bev_frame_is_heading_only_lidar_ego_pose(root):
    ds = NuScenesDataset(root, VERSION)
    from laptnet_cli.frames import global_from_grid

    mat = global_from_grid(ds, "scene-0002_k0")  # ego at (100, 200), heading +90 deg
    assert np.allclose(mat @ [1, 0, 0, 1], [100, 201, 0, 1])
    assert np.allclose(mat @ [0, 1, 0, 1], [99, 200, 0, 1])


def test_lidar_sweep_chain_and_min_distance(root):
    ds = NuScenesDataset(root, VERSION)
    pts = np.array([[0.5, 0, 0, 1, 0], [3, 4, 0, 2, 1], [10, 0, 0, 3, 2]])
    for name in ["samples/LIDAR_TOP/scene-0001_lk1", "sweeps/LIDAR_TOP/scene-0001_lsweep",
                 "samples/LIDAR_TOP/scene-0001_lk0"]:
        write_points(root / f"{name}.pcd.bin", pts)
    sweeps = lidar_sweeps(ds, "scene-0001_lk1", nsweeps=5, min_distance=1.0)
    assert [sd.token for _, _, sd in sweeps] == ["scene-0001_lk1", "scene-0001_lsweep", "scene-0001_lk0"]
    assert all(p.shape == (2, 5) and p.dtype == np.float32 for p, _, _ in sweeps)  # 0.5 m point dropped
    # the sweep's ego is at x = 501: its LiDAR origin (1, 0, 2) is at (502, 200, 2)
    assert np.allclose(sweeps[1][1][:3, 3], [502, 200, 2])
    assert len(lidar_sweeps(ds, "scene-0001_lk1", nsweeps=1)) == 1
    with pytest.raises(LaptnetError, match="nsweeps"):
        lidar_sweeps(ds, "scene-0001_lk1", nsweeps=0)


def test_lidar_file_validation(tmp_path):
    good = tmp_path / "good.pcd.bin"
    write_points(good, [[1, 2, 3, 4, 5]])
    assert load_lidar_points(good).tolist() == [[1, 2, 3, 4, 5]]
    truncated = tmp_path / "trunc.pcd.bin"
    truncated.write_bytes(good.read_bytes()[:-3])
    with pytest.raises(LaptnetError, match=r"trunc\.pcd\.bin: truncated"):
        load_lidar_points(truncated)
    nan = tmp_path / "nan.pcd.bin"
    write_points(nan, [[1, np.nan, 3, 4, 5]])
    with pytest.raises(LaptnetError, match="non-finite"):
        load_lidar_points(nan)
    for bad in ([[1, 2, np.inf, 4, 5], [0, 0, 0, 0, 0]], [[1, 2, 3, 4, 5], [0, -np.inf, 0, 0, 0]],
                [[3e38, -3e38, 1, 2, 3], [0, 0, 0, np.nan, np.inf]]):
        write_points(nan, bad)
        with pytest.raises(LaptnetError, match=r"1 points with non-finite"):
            load_lidar_points(nan)
    write_points(good, [[3e38, -3e38, 0, 0, 0]])  # huge but finite: accepted
    assert load_lidar_points(good).shape == (1, 5)
    with pytest.raises(LaptnetError, match="LiDAR file missing"):
        load_lidar_points(tmp_path / "none.pcd.bin")


@pytest.mark.parametrize(
    "damage, message",
    [
        (lambda v: (v / "sample_annotation.json").unlink(), r"sample_annotation\.json: table missing"),
        (lambda v: (v / "scene.json").write_text('[{"token": "x",'), r"scene\.json: malformed JSON"),
        (lambda v: (v / "scene.json").write_text('{"token": "x"}'), r"scene\.json: expected a JSON list"),
        (lambda v: (v / "log.json").write_text('[{"location": "x"}]'), r"log\.json: record 0 .* no field 'token'"),
        (lambda v: (v / "ego_pose.json").write_text("[]"), r"sample_data\.json: .* unknown ego_pose_token"),
        (lambda v: (v / "instance.json").write_text("[]"), r"sample_annotation\.json: .* unknown instance_token"),
    ],
)
def test_bad_tables_give_one_line_errors(root, damage, message):
    damage(root / VERSION)
    with pytest.raises(LaptnetError, match=message) as err:
        NuScenesDataset(root, VERSION)
    assert "\n" not in str(err.value)


def test_bad_annotation_vector_names_the_field(root):
    path = root / VERSION / "sample_annotation.json"
    anns = json.loads(path.read_text())
    anns[1]["size"] = [1, 2]
    path.write_text(json.dumps(anns))
    with pytest.raises(LaptnetError, match=r"a_ped field 'size' must be 3 finite numbers"):
        NuScenesDataset(root, VERSION)


def test_unknown_version_folder_lists_what_exists(root):
    with pytest.raises(LaptnetError, match=r"v1\.0-trainval: no such version folder \(found: v1\.0-handmade\)"):
        NuScenesDataset(root, "v1.0-trainval")


def run_cli(*args):
    return subprocess.run([sys.executable, "-m", "laptnet_cli", *args], capture_output=True, text=True, timeout=120)


def test_cli_error_is_one_line_without_traceback(root):
    (root / VERSION / "scene.json").write_text("[{")
    proc = run_cli("info", "--dataroot", str(root), "--version", VERSION)
    assert proc.returncode == 2
    assert proc.stderr.strip().count("\n") == 0 and "Traceback" not in proc.stderr
    assert "scene.json: malformed JSON" in proc.stderr
    debug = run_cli("--debug", "info", "--dataroot", str(root), "--version", VERSION)
    assert debug.returncode != 0 and "Traceback" in debug.stderr


def test_info_reports_counts_and_missing_files(root):
    from laptnet_cli.info import dataset_summary

    summary = dataset_summary(NuScenesDataset(root, VERSION))
    assert summary["scenes"] == 2 and summary["samples"] == 4
    for condition in ("night", "dry"):
        entry = summary["conditions"][condition]
        assert (entry["scenes"], entry["samples"]) == (1, 2)
        assert sum(entry["samples_by_split"].values()) == 2 and set(entry["samples_by_split"]) == set(summary["splits"])
    assert [row["samples"] for row in summary["scene_list"]] == [2, 2]
    assert [row["name"] for row in summary["scene_list"]] == sorted(row["name"] for row in summary["scene_list"])
    assert summary["boxes"] == {"vehicle": 1, "human": 1, "movable_object": 1}
    assert summary["files_checked"] == 8 and len(summary["missing_files"]) == 8
    assert "map expansion file missing" in summary["maps"]["singapore-onenorth"]["error"]


def test_index_cache_serves_the_second_load_and_notices_edits(root, tmp_path, monkeypatch):
    monkeypatch.setenv("LAPTNET_CACHE_DIR", str(tmp_path / "cache"))
    first = NuScenesDataset(root, VERSION)
    second = NuScenesDataset(root, VERSION)
    assert not first.from_cache and second.from_cache
    assert [s.token for s in second.samples()] == [s.token for s in first.samples()]
    assert np.array_equal(second.annotations("scene-0001_k0").size, first.annotations("scene-0001_k0").size)
    token = "scene-0001_k1_cam"
    assert second.sample_data(token).camera_intrinsic.tolist() == first.sample_data(token).camera_intrinsic.tolist()
    # an edited table is read again, not served from the stale index
    path = root / VERSION / "scene.json"
    scenes = json.loads(path.read_text())
    scenes[0]["description"] = "Edited, rain"
    path.write_text(json.dumps(scenes))
    third = NuScenesDataset(root, VERSION)
    assert not third.from_cache and third.scenes[1].description == "Edited, rain"
    # an edit that keeps the size and puts the old mtime back is still noticed (ctime)
    import os

    before = path.stat()
    scenes[0]["description"] = "Edited, snow"
    path.write_text(json.dumps(scenes))
    os.utime(path, ns=(before.st_atime_ns, before.st_mtime_ns))
    assert path.stat().st_size == before.st_size and path.stat().st_mtime_ns == before.st_mtime_ns
    assert NuScenesDataset(root, VERSION).scenes[1].description == "Edited, snow"
    # a splits.json appearing changes the index too
    (root / VERSION / "splits.json").write_text(json.dumps({"val": ["scene-0001"]}))
    assert NuScenesDataset(root, VERSION).scenes[0].split == "val"
    monkeypatch.setenv("LAPTNET_CACHE_DIR", "")
    assert not NuScenesDataset(root, VERSION).from_cache
    # a corrupt cache file is ignored
    monkeypatch.setenv("LAPTNET_CACHE_DIR", str(tmp_path / "cache"))
    for f in (tmp_path / "cache").iterdir():
        f.write_bytes(b"not a pickle")
    assert not NuScenesDataset(root, VERSION).from_cache


@pytest.mark.parametrize(
    "table, field, value, message",
    [
        ("ego_pose", "rotation", [0, 0, 0, 0], r"ego_pose\.json: record .* 'rotation' must be a quaternion"),
        ("sample_annotation", "rotation", [1, 0, 0], r"sample_annotation\.json: record a_car field 'rotation'"),
        ("sample", "timestamp", "soon", r"sample\.json: record .* 'timestamp' must be an integer"),
        ("sample_data", "timestamp", None, r"sample_data\.json: record .* 'timestamp' must be an integer"),
    ],
)
def test_bad_values_are_named(root, table, field, value, message):
    path = root / VERSION / f"{table}.json"
    records = json.loads(path.read_text())
    records[0][field] = value
    path.write_text(json.dumps(records))
    with pytest.raises(LaptnetError, match=message):
        NuScenesDataset(root, VERSION)


def test_broken_lidar_prev_chain_is_an_error(root):
    path = root / VERSION / "sample_data.json"
    records = json.loads(path.read_text())
    for rec in records:
        if rec["token"] == "scene-0001_lk1":
            rec["prev"] = "vanished"
    path.write_text(json.dumps(records))
    ds = NuScenesDataset(root, VERSION)
    write_points(root / "samples/LIDAR_TOP/scene-0001_lk1.pcd.bin", [[5, 0, 0, 1, 0]])
    assert len(lidar_sweeps(ds, "scene-0001_lk1", nsweeps=1)) == 1
    with pytest.raises(LaptnetError, match="prev chain of scene-0001_lk1 references unknown sample_data vanished"):
        lidar_sweeps(ds, "scene-0001_lk1", nsweeps=2)


def test_ctrl_c_exits_130_with_one_line(root):
    script = (
        "import sys, laptnet_cli.info as info\n"
        "def interrupted(*a, **k):\n"
        "    raise KeyboardInterrupt\n"
        "info.print_dataset_info = interrupted\n"
        "from laptnet_cli.cli import main\n"
        "main(sys.argv[1:])\n"
    )
    proc = subprocess.run([sys.executable, "-c", script, "info", "--dataroot", str(root), "--version", VERSION],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 130 and proc.stderr.strip() == "interrupted"


def test_box_columns_of_several_samples(root):
    ds = NuScenesDataset(root, VERSION)
    tokens = ["scene-0001_k1", "scene-0001_k0", "scene-0001_k1", "scene-0001_k0"]  # empty ones first and between
    *columns, counts = ds.box_columns_many(tokens)
    assert counts.tolist() == [len(ds.annotations(t)) for t in tokens]
    for got, *each in zip(columns, *(ds.box_columns(t) for t in tokens), strict=True):
        np.testing.assert_array_equal(got, np.concatenate(each))
    assert [len(c) for c in ds.box_columns_many([])] == [0] * 6
