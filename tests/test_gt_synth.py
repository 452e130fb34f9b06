"""gen-gt on the synthetic world: what the generator placed appears at the right cells.

Expectations come from the raw JSON tables and map files only (pyquaternion, the devkit's Box,
shapely covers per cell centre; see tests/gt_oracle.py), never from laptnet code.
"""

import json
from pathlib import Path

import numpy as np
import pytest
from pyquaternion import Quaternion

from gt_oracle import assert_grid_equal, expected_grids, raw_tables
from laptnet_cli.conventions import GridConfig
from laptnet_cli.gt.format import GroundTruth
from laptnet_cli.gt.stage import generate_gt

VERSION = "v1.0-synth"
LAYERS = ("drivable_area", "walkway", "ped_crossing", "carpark_area")
CLASSES = ["vehicle", "human", "movable_object", *LAYERS]


@pytest.fixture(scope="module")
def world(synth_root):
    """The session's synthetic dataset (tests/conftest.py)."""
    return Path(synth_root)


@pytest.fixture(scope="module")
def tables(world):
    return raw_tables(world, VERSION)


@pytest.fixture(scope="module")
def gt_out(world, tmp_path_factory):
    out = tmp_path_factory.mktemp("gt") / "gt"
    summary = generate_gt(world, VERSION, out, classes=CLASSES, progress=False, shard_size=4)
    return out, summary


def _ego_yaw_deg(tables, sample_token):
    channel = {s["token"]: s["channel"] for s in tables["sensor"]}
    calib = {c["token"]: channel[c["sensor_token"]] for c in tables["calibrated_sensor"]}
    sd = next(x for x in tables["sample_data"] if x["sample_token"] == sample_token and x["is_key_frame"]
              and calib[x["calibrated_sensor_token"]] == "LIDAR_TOP")
    pose = next(p for p in tables["ego_pose"] if p["token"] == sd["ego_pose_token"])
    return np.degrees(Quaternion(pose["rotation"]).yaw_pitch_roll[0]), pose


def test_rows_follow_scene_name_then_timestamp_with_splits(world, tables, gt_out):
    out, _ = gt_out
    gt = GroundTruth.open(out)
    scene_name = {s["token"]: s["name"] for s in tables["scene"]}
    expect = sorted(tables["sample"], key=lambda s: (scene_name[s["scene_token"]], s["timestamp"]))
    assert gt.tokens == [s["token"] for s in expect]
    splits = json.loads((Path(world) / VERSION / "splits.json").read_text())
    for token in gt.tokens:
        meta = gt.meta(token)
        listed = [name for name, scenes in splits.items() if meta["scene_name"] in scenes]
        assert meta["split"] == (listed[0] if listed else "")


@pytest.mark.oracle  # expected_grids uses the devkit's Box
def test_grids_match_the_raw_tables_incl_rotated_egos(world, tables, gt_out):
    out, summary = gt_out
    gt = GroundTruth.open(out)
    yaws = [_ego_yaw_deg(tables, tok)[0] for tok in gt.tokens]
    assert any(min(abs((y % 90) - 0), abs((y % 90) - 90)) > 10 for y in yaws), yaws  # a truly rotated ego
    seen = {c: 0 for c in CLASSES}
    for token in gt.tokens:
        expect = expected_grids(world, token, gt.grid, version=VERSION, layers=LAYERS, tables=tables)
        got = gt.grids(token)
        for name in CLASSES:
            assert_grid_equal(got[name], expect, name, token)
            seen[name] += int(expect[name].sum())
    assert all(seen[c] for c in CLASSES[:5]), seen  # carpark / crossings need not be near every route
    assert summary["positive_fraction"]["drivable_area"] > 0.05


def test_box_centres_land_in_their_class_cells(world, tables, gt_out):
    """Hand arithmetic: the cell holding a box centre is set, for boxes wide enough to cover it."""
    out, _ = gt_out
    gt = GroundTruth.open(out)
    cat = {c["token"]: c["name"] for c in tables["category"]}
    inst_cat = {i["token"]: cat[i["category_token"]] for i in tables["instance"]}
    checked = 0
    for token in gt.tokens:
        yaw, pose = _ego_yaw_deg(tables, token)
        c, s = np.cos(np.radians(yaw)), np.sin(np.radians(yaw))
        grids = gt.grids(token)
        for a in tables["sample_annotation"]:
            if a["sample_token"] != token or min(a["size"][:2]) < 1.0:
                continue
            dx_, dy_ = a["translation"][0] - pose["translation"][0], a["translation"][1] - pose["translation"][1]
            x, y = c * dx_ + s * dy_, -s * dx_ + c * dy_  # into the ego heading frame
            if not (-49 < x < 49 and -49 < y < 49):
                continue
            i, j = int(np.floor((x + 50) / 0.5)), int(np.floor((y + 50) / 0.5))
            assert grids[inst_cat[a["instance_token"]].split(".")[0]][i, j], (token, a["token"])
            checked += 1
    assert checked > 10


@pytest.mark.oracle  # expected_grids uses the devkit's Box
def test_min_visibility_on_the_synthetic_world(world, tables, tmp_path):
    boxes = ["vehicle", "human", "movable_object"]
    generate_gt(world, VERSION, tmp_path / "k3", classes=boxes, min_visibility=3, progress=False)
    gt = GroundTruth.open(tmp_path / "k3")
    removed = 0
    for token in gt.tokens:
        full = expected_grids(world, token, gt.grid, version=VERSION, layers=(), tables=tables)
        k3 = expected_grids(world, token, gt.grid, min_visibility=3, version=VERSION, layers=(), tables=tables)
        got = gt.grids(token)
        for name in boxes:
            assert_grid_equal(got[name], k3, name, f"{token} K=3")
            removed += int(full[name].sum() - k3[name].sum())
    low = sum(1 for a in tables["sample_annotation"] if int(a["visibility_token"] or 0) < 3)
    assert low > 0 and removed > 0


@pytest.mark.oracle  # expected_grids uses the devkit's Box
def test_other_grid_config(world, tables, tmp_path):
    grid = GridConfig((-30.0, 30.0, 0.25), (-20.0, 20.0, 0.4))
    generate_gt(world, VERSION, tmp_path / "g", classes=CLASSES, grid=grid, progress=False, fmt="npz")
    gt = GroundTruth.open(tmp_path / "g")
    assert (gt.H, gt.W) == (240, 100)
    token = gt.tokens[-1]
    expect = expected_grids(world, token, grid, version=VERSION, layers=LAYERS, tables=tables)
    for name, got in gt.grids(token).items():
        assert_grid_equal(got, expect, name, token)
