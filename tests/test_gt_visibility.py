"""gen-gt's visibility columns (spec §3 Visibility): per box class and cell the highest visibility_token
of the boxes that set the cell, 0 where none.

Checked against an independent computation from the raw JSON tables (pyquaternion poses, the devkit's
Box corners, shapely ``covers`` box after box on every cell centre, the highest level kept per cell),
on a hand-made world with overlapping boxes of every level and empty tokens, and on the session's
synthetic dataset (all four levels); both raster rules against gen-gt's own ``--min-visibility``
deletion (a cell is set by a box of level >= K iff its highest level is >= K); the Parquet column
read with plain pyarrow; verify on damaged columns; old folders without the columns.
"""

import json
import shutil
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import shapely
from pyquaternion import Quaternion

from gt_oracle import raw_tables
from handmade import VERSION, make_dataset
from laptnet_cli.conventions import GridConfig
from laptnet_cli.gt.format import GroundTruth
from laptnet_cli.gt.stage import generate_gt
from test_gt_pipeline import _write_map

BOXES = ("vehicle", "human", "movable_object")
GRID = GridConfig((-20.0, 20.0, 0.5), (-15.0, 15.0, 0.25))
SYNTH = "v1.0-synth"


def _yaw(deg):
    return list(Quaternion(axis=[0, 0, 1], degrees=deg).elements)


#: Overlapping boxes of every level (and empty tokens) around the ego of scene-0001_k0 (x = 500, y = 200,
#: heading 0) and scene-0002_k1 (x = 102, heading 90 degrees): instance -> (visibility, centre, size, yaw).
OVERLAPS = [
    ("scene-0001_k0", "i_car", "2", (511.0, 200.5, 0.8), (2.0, 4.0, 1.5), 20.0),  # over a_car (level 4)
    ("scene-0001_k0", "i_car", "", (490.0, 195.0, 0.8), (2.0, 4.0, 1.5), 0.0),
    ("scene-0001_k0", "i_car", "1", (491.0, 195.8, 0.8), (2.0, 4.4, 1.5), 30.0),  # over the empty one
    ("scene-0001_k0", "i_car", "3", (495.0, 207.0, 0.8), (2.2, 5.0, 1.5), 75.0),
    ("scene-0001_k0", "i_car", "3", (496.0, 208.0, 0.8), (2.2, 5.0, 1.5), -15.0),  # two of one level
    ("scene-0001_k0", "i_ped", "1", (505.3, 203.2, 0.9), (0.8, 0.9, 1.8), 40.0),  # over a_ped (empty)
    ("scene-0001_k0", "i_cone", "4", (502.0, 190.0, 0.3), (1.0, 1.0, 0.7), 0.0),
    ("scene-0001_k0", "i_cone", "2", (502.4, 190.3, 0.3), (1.0, 1.2, 0.7), 30.0),
    ("scene-0002_k1", "i_car", "4", (97.3, 207.1, 0.8), (1.9, 4.6, 1.6), 30.0),
    ("scene-0002_k1", "i_car", "1", (98.0, 207.5, 0.8), (1.9, 4.6, 1.6), -10.0),
    ("scene-0002_k1", "i_ped", "3", (101.2, 198.4, 0.9), (0.7, 0.8, 1.8), 10.0),
    ("scene-0002_k1", "i_cone", "", (104.4, 192.6, 0.3), (0.9, 1.3, 0.7), 45.0),
]


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    root = make_dataset(tmp_path_factory.mktemp("vis") / "data")
    path = root / VERSION / "sample_annotation.json"
    anns = json.loads(path.read_text())
    for k, (sample, inst, vis, centre, size, yaw) in enumerate(OVERLAPS):
        anns.append({"token": f"a_vis{k}", "sample_token": sample, "instance_token": inst, "visibility_token": vis,
                     "translation": list(centre), "size": list(size), "rotation": _yaw(yaw), "attribute_tokens": [],
                     "num_lidar_pts": 1, "num_radar_pts": 0, "prev": "", "next": ""})
    path.write_text(json.dumps(anns))
    _write_map(root)
    return root


@pytest.fixture(autouse=True)
def _no_index_cache(monkeypatch, tmp_path):
    monkeypatch.setenv("LAPTNET_CACHE_DIR", str(tmp_path / "cache"))


def expected_visibility(tables, sample_token, grid):
    """{box class: uint8 (H, W)} and {box class: footprints} from the raw tables alone: per box (devkit Box,
    pyquaternion pose reduced to its heading), the cells whose centre it covers take its level if higher."""
    from nuscenes.utils.data_classes import Box

    channel = {s["token"]: s["channel"] for s in tables["sensor"]}
    calib = {c["token"]: channel[c["sensor_token"]] for c in tables["calibrated_sensor"]}
    lidar = next(sd for sd in tables["sample_data"] if sd["sample_token"] == sample_token and sd["is_key_frame"]
                 and calib[sd["calibrated_sensor_token"]] == "LIDAR_TOP")
    pose = next(p for p in tables["ego_pose"] if p["token"] == lidar["ego_pose_token"])
    rot = Quaternion(pose["rotation"]).rotation_matrix
    heading = Quaternion(axis=[0, 0, 1], angle=np.arctan2(rot[1, 0], rot[0, 0]))
    xs, ys = grid.cell_centres()
    centres = shapely.points(*np.meshgrid(xs, ys, indexing="ij"))  # (H, W)
    category = {c["token"]: c["name"] for c in tables["category"]}
    of_instance = {i["token"]: category[i["category_token"]] for i in tables["instance"]}
    out = {name: np.zeros((grid.H, grid.W), np.uint8) for name in BOXES}
    shapes = {name: [] for name in BOXES}
    for a in tables["sample_annotation"]:
        prefix = of_instance[a["instance_token"]].split(".")[0]
        if a["sample_token"] != sample_token or prefix not in out:
            continue
        box = Box(a["translation"], a["size"], Quaternion(a["rotation"]))
        box.translate(-np.array(pose["translation"]))
        box.rotate(heading.inverse)
        footprint = shapely.Polygon(box.bottom_corners()[:2].T)
        level = int(a["visibility_token"] or 0)
        covered = shapely.covers(footprint, centres)
        out[prefix][covered] = np.maximum(out[prefix][covered], level)
        shapes[prefix].append(footprint)
    return out, shapes


def assert_levels_equal(got, expect, shapes, grid, what):
    """Equal on every cell but those whose centre lies within 1e-6 m of a footprint's edge (two float64
    evaluations of one transform decide a centre on an edge either way; see gt_oracle.assert_grid_equal)."""
    diff = np.argwhere(got != expect)
    if not len(diff):
        return
    xs, ys = grid.cell_centres()
    points = shapely.points(xs[diff[:, 0]], ys[diff[:, 1]])
    near = np.min([shapely.distance(p.boundary, points) for p in shapes], axis=0)
    assert (near < 1e-6).all(), f"{what}: cells {diff[near >= 1e-6][:5].tolist()} differ away from any edge"
    assert len(diff) <= 8, f"{what}: {len(diff)} edge cells differ"


@pytest.mark.oracle
def test_visibility_columns_match_the_raw_tables(world, tmp_path):
    generate_gt(world, VERSION, tmp_path / "gt", classes=[*BOXES, "drivable_area"], grid=GRID, progress=False,
                shard_size=3)
    gt = GroundTruth.open(tmp_path / "gt")
    assert gt.visibility_classes == BOXES
    assert gt.manifest["visibility"] == {"classes": list(BOXES), "packing": "u8-row-major"}
    tables = raw_tables(world, VERSION)
    seen = set()
    for token in gt.tokens:
        expect, shapes = expected_visibility(tables, token, GRID)
        vis, grids = gt.visibility(token), gt.get(token)
        for name in BOXES:
            assert vis[name].dtype == np.uint8 and vis[name].shape == (GRID.H, GRID.W)
            assert_levels_equal(vis[name], expect[name], shapes[name], GRID, f"{token} {name}")
            assert not (vis[name] > 0)[~grids[name]].any()
            seen |= set(np.unique(vis[name][grids[name]]).tolist())
    # every level, and set cells of level 0 (boxes with an empty token alone)
    assert seen == {0, 1, 2, 3, 4}
    # a hand-worked cell: the centre (511.0, 200.5) is under a_car (level 4) and the level-2 car
    k = gt.tokens.index("scene-0001_k0")
    i, j = int((11.0 + 20) / 0.5), int((0.5 + 15) / 0.25)
    assert gt.visibility(gt.tokens[k])["vehicle"][i, j] == 4
    # the empty-token pedestrian's own cells (not under the level-1 one) are set with level 0
    ped = gt.visibility("scene-0001_k0")["human"]
    assert ((ped == 0) & gt.get("scene-0001_k0")["human"]).any() and (ped == 1).any()


@pytest.mark.oracle
def test_detection_classes_and_unions_get_their_columns(world, tmp_path):
    """Every box class has its column: a detection class and a union of two (by their class_definitions), each
    the highest level of the boxes it is made of (the hand-made cars are all vehicle.car, the pedestrians adults,
    the cones traffic cones)."""
    generate_gt(world, VERSION, tmp_path / "gt", classes=["car", "small=pedestrian+traffic_cone", "walkway"],
                grid=GRID, progress=False)
    gt = GroundTruth.open(tmp_path / "gt")
    assert gt.visibility_classes == ("car", "small") and gt.box_classes == ("car", "small")
    tables = raw_tables(world, VERSION)
    for token in gt.tokens:
        expect, shapes = expected_visibility(tables, token, GRID)
        vis = gt.visibility(token)
        assert_levels_equal(vis["car"], expect["vehicle"], shapes["vehicle"], GRID, f"{token} car")
        assert_levels_equal(vis["small"], np.maximum(expect["human"], expect["movable_object"]),
                            shapes["human"] + shapes["movable_object"], GRID, f"{token} small")


@pytest.mark.oracle
def test_visibility_on_the_synthetic_dataset_with_all_four_levels(synth_root, tmp_path):
    tables = raw_tables(synth_root, SYNTH)
    assert {a["visibility_token"] for a in tables["sample_annotation"]} >= {"1", "2", "3", "4"}
    grid = GridConfig((-32.0, 32.0, 0.5), (-32.0, 32.0, 0.5))
    generate_gt(synth_root, SYNTH, tmp_path / "gt", classes=list(BOXES), grid=grid, progress=False)
    gt = GroundTruth.open(tmp_path / "gt")
    seen = set()
    for token in gt.tokens:
        expect, shapes = expected_visibility(tables, token, grid)
        vis = gt.visibility(token)
        for name in BOXES:
            assert_levels_equal(vis[name], expect[name], shapes[name], grid, f"{token} {name}")
            seen |= set(np.unique(vis[name]).tolist())
    assert seen == {0, 1, 2, 3, 4}


@pytest.mark.parametrize("rule", ["exact", "field"])
@pytest.mark.parametrize("data", ["synthetic", "overlaps"])
def test_levels_agree_with_deletion_for_both_rules(synth_root, world, tmp_path, rule, data):
    """A cell's highest level is >= K iff a box of level >= K sets it: exactly the grid of gen-gt
    --min-visibility K (which deletes the others), by each rule's own way of setting cells; on the
    synthetic dataset and on the hand-made boxes that overlap at different levels."""
    root, version, grid = ((synth_root, SYNTH, GridConfig((-25.0, 25.0, 0.5), (-25.0, 25.0, 0.5)))
                           if data == "synthetic" else (world, VERSION, GRID))
    kw = dict(classes=list(BOXES), grid=grid, progress=False, raster_rule=rule)
    generate_gt(root, version, tmp_path / "all", **kw)
    gt = GroundTruth.open(tmp_path / "all")
    levels = {}
    for k in (1, 2, 3, 4):
        generate_gt(root, version, tmp_path / f"k{k}", min_visibility=k, **kw)
        levels[k] = GroundTruth.open(tmp_path / f"k{k}")
    assert all(levels[k].visibility_classes == BOXES for k in levels)  # deletion GT has its columns too
    hit = {k: 0 for k in levels}
    for token in gt.tokens:
        vis, grids = gt.visibility(token), gt.get(token)
        for name in BOXES:
            assert not (vis[name] > 0)[~grids[name]].any()
            for k, folder in levels.items():
                np.testing.assert_array_equal(vis[name] >= k, folder.get(token)[name], f"{rule} {token} {name} K={k}")
                np.testing.assert_array_equal(folder.visibility(token)[name], np.where(vis[name] >= k, vis[name], 0))
                hit[k] += int((vis[name] == k).sum())
    assert all(hit.values()), hit


def test_plain_pyarrow_and_npz_read_the_same_levels(world, tmp_path):
    kw = dict(classes=["human", "drivable_area", "vehicle"], grid=GRID, progress=False)
    generate_gt(world, VERSION, tmp_path / "pq", **kw)
    generate_gt(world, VERSION, tmp_path / "npz", fmt="npz", **kw)
    gt = GroundTruth.open(tmp_path / "pq")
    manifest = json.loads((tmp_path / "pq" / "manifest.json").read_text())
    assert manifest["visibility"]["classes"] == ["human", "vehicle"]  # box classes, in class order
    assert manifest["columns"][-2:] == ["visibility_human", "visibility_vehicle"]
    table = pq.read_table(tmp_path / "pq" / manifest["shards"][0]["file"])
    assert table.schema.field("visibility_vehicle").type == pa.binary()
    for row in table.to_pylist():
        raw = np.frombuffer(row["visibility_vehicle"], np.uint8)
        assert raw.size == GRID.H * GRID.W
        np.testing.assert_array_equal(raw.reshape(GRID.H, GRID.W), gt.visibility(row["sample_token"])["vehicle"])
    with np.load(sorted((tmp_path / "npz").glob("part-*.npz"))[0]) as npz:
        assert npz["visibility_vehicle"].dtype == np.uint8 and npz["visibility_vehicle"].shape[1] == GRID.H * GRID.W
        for r, token in enumerate(npz["sample_token"].tolist()):
            np.testing.assert_array_equal(npz["visibility_human"][r].reshape(GRID.H, GRID.W),
                                          gt.visibility(token)["human"])


def _rewrite_column(folder: Path, column: str, change):
    """Change one column of the first shard and refresh its sha256 in the manifest (verify then looks
    past the checksums at the values)."""
    from laptnet_cli.shards import sha256_file

    manifest = json.loads((folder / "manifest.json").read_text())
    path = folder / manifest["shards"][0]["file"]
    table = pq.read_table(path)
    values = np.stack([np.frombuffer(v, np.uint8) for v in table.column(column).to_pylist()]).copy()
    change(values)
    table = table.set_column(table.column_names.index(column), column, pa.array([v.tobytes() for v in values]))
    pq.write_table(table, path)
    manifest["shards"][0]["sha256"] = sha256_file(path)
    (folder / "manifest.json").write_text(json.dumps(manifest))


def test_verify_checks_the_visibility_columns(world, tmp_path):
    from laptnet_cli.verify import verify_output

    generate_gt(world, VERSION, tmp_path / "gt", classes=list(BOXES), grid=GRID, progress=False)
    assert verify_output(tmp_path / "gt")[0] == []

    high = tmp_path / "high"
    shutil.copytree(tmp_path / "gt", high)
    _rewrite_column(high, "visibility_vehicle", lambda v: v.__setitem__((0, 0), 5))
    problems = verify_output(high)[0]
    assert len(problems) >= 1 and any("levels up to 5" in p for p in problems), problems

    stray = tmp_path / "stray"
    shutil.copytree(tmp_path / "gt", stray)
    _rewrite_column(stray, "visibility_human", lambda v: v.__setitem__((0, 0), 2))  # cell (0, 0) holds no human
    assert any("where the class grid is 0" in p for p in verify_output(stray)[0])

    from laptnet_cli.shards import sha256_file

    dropped = tmp_path / "dropped"  # the manifest names a column the shard lacks
    shutil.copytree(tmp_path / "gt", dropped)
    manifest = json.loads((dropped / "manifest.json").read_text())
    path = dropped / manifest["shards"][0]["file"]
    pq.write_table(pq.read_table(path).drop_columns(["visibility_human"]), path)
    manifest["shards"][0]["sha256"] = sha256_file(path)
    (dropped / "manifest.json").write_text(json.dumps(manifest))
    assert any("visibility_human" in p and "\n" not in p for p in verify_output(dropped)[0])

    missing = tmp_path / "missing"
    shutil.copytree(tmp_path / "gt", missing)
    manifest = json.loads((missing / "manifest.json").read_text())
    manifest["visibility"]["classes"] = ["vehicle", "human"]
    (missing / "manifest.json").write_text(json.dumps(manifest))
    assert any("no visibility column for the box class(es) movable_object" in p for p in verify_output(missing)[0])


def test_old_folders_without_the_columns_still_load(world, tmp_path):
    """GT written before the columns existed: the same folder with the columns and the key removed."""
    from laptnet_cli.errors import LaptnetError
    from laptnet_cli.shards import sha256_file
    from laptnet_cli.verify import verify_output

    generate_gt(world, VERSION, tmp_path / "gt", classes=[*BOXES, "walkway"], grid=GRID, progress=False)
    manifest = json.loads((tmp_path / "gt" / "manifest.json").read_text())
    for shard in manifest["shards"]:
        path = tmp_path / "gt" / shard["file"]
        table = pq.read_table(path)
        pq.write_table(table.drop_columns([f"visibility_{c}" for c in BOXES]), path)
        shard["sha256"] = sha256_file(path)
    del manifest["visibility"]
    manifest["columns"] = manifest["columns"][: -len(BOXES)]
    (tmp_path / "gt" / "manifest.json").write_text(json.dumps(manifest))
    old, new = GroundTruth.open(tmp_path / "gt"), GroundTruth.open(tmp_path / "gt")
    assert old.visibility_classes == () and verify_output(tmp_path / "gt")[0] == []
    token = old.tokens[0]
    assert old.visibility(token) == {} and set(new.get(token)) == {*BOXES, "walkway"}
    with pytest.raises(LaptnetError, match="rerun laptnet gen-gt") as err:
        old.require_visibility("--min-visibility")
    assert str(tmp_path / "gt") in str(err.value) and "\n" not in str(err.value)
