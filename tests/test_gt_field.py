"""``gen-gt --raster-rule field``: the field's labels equal the devkit-based computation cell for cell.

The oracle is what the field's code does with the official nuscenes-devkit: boxes as
Lift-Splat-Shoot's ``get_binimg`` (devkit ``Box``, pyquaternion, ``round((p - [xmin, ymin]) / [dx,
dy])``, ``cv2.fillPoly`` per box), map layers as ``NuScenesMap.get_map_mask`` of the ego's patch at
``heading - 90`` degrees, flipped along its columns. Checked on the session's synthetic world (all
five default classes) and on hand-made boxes and polygons at cell corners, rotated 45 degrees,
with holes and overlaps; plus the option's checks and the manifest key.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
import shapely

from handmade import VERSION, add_boxes, make_dataset, set_ego_pose, write_map
from laptnet_cli.conventions import BOX_CLASSES, DEFAULT_CLASSES, GridConfig
from laptnet_cli.errors import LaptnetError
from laptnet_cli.gt import field
from laptnet_cli.gt.targets import sample_grids
from laptnet_cli.nuscenes import NuScenesDataset
from oracles import require

SYNTH = "v1.0-synth"


# -- the oracle: the field's computation, with the devkit ---------------------------------------------
def devkit_field_grids(nusc, maps: dict, sample_token: str, classes, grid: GridConfig) -> dict:
    """Every class of one sample, computed the field's way with the devkit (not laptnet's code)."""
    import cv2
    from nuscenes.eval.common.utils import quaternion_yaw
    from nuscenes.map_expansion.map_api import NuScenesMap
    from nuscenes.utils.data_classes import Box
    from pyquaternion import Quaternion

    rec = nusc.get("sample", sample_token)
    pose = nusc.get("ego_pose", nusc.get("sample_data", rec["data"]["LIDAR_TOP"])["ego_pose_token"])
    (xmin, xmax, dx), (ymin, ymax, dy) = grid.xbound, grid.ybound
    out = {}
    for name in classes:
        if name in BOX_CLASSES:
            img = np.zeros((grid.H, grid.W), dtype=np.uint8)
            for token in rec["anns"]:
                ann = nusc.get("sample_annotation", token)
                if not ann["category_name"].startswith(BOX_CLASSES[name]):
                    continue
                box = Box(ann["translation"], ann["size"], Quaternion(ann["rotation"]))
                box.translate(-np.array(pose["translation"]))
                box.rotate(Quaternion(pose["rotation"]).inverse)
                pts = np.round((box.bottom_corners()[:2].T - [xmin, ymin]) / [dx, dy]).astype(np.int32)
                pts[:, [1, 0]] = pts[:, [0, 1]]
                cv2.fillPoly(img, [pts], 1)
            out[name] = img.astype(bool)
        else:
            location = nusc.get("log", nusc.get("scene", rec["scene_token"])["log_token"])["location"]
            if location not in maps:
                maps[location] = NuScenesMap(str(nusc.dataroot), location)
            yaw = quaternion_yaw(Quaternion(pose["rotation"]))
            patch = (pose["translation"][0], pose["translation"][1], xmax - xmin, ymax - ymin)
            mask = maps[location].get_map_mask(patch, yaw / np.pi * 180 - 90, [name], (grid.H, grid.W))
            out[name] = np.flip(mask, axis=-1)[0].astype(bool)
    return out


def assert_equal_to_devkit(root, version, classes, grid, min_positive=None) -> dict:
    """Compare every sample and class; returns the positive cells per class (both sides equal)."""
    require("nuscenes")
    from nuscenes.nuscenes import NuScenes

    nusc = NuScenes(version, str(root), verbose=False)
    ds = NuScenesDataset(root, version)
    maps, positives = {}, dict.fromkeys(classes, 0)
    for sample in ds.samples():
        ours = sample_grids(ds, sample, classes, grid, raster_rule="field")
        theirs = devkit_field_grids(nusc, maps, sample.token, classes, grid)
        for name in classes:
            differ = np.argwhere(ours[name] != theirs[name])
            assert not len(differ), f"{sample.token} {name}: {len(differ)} cells differ, e.g. {differ[:5].tolist()}"
            positives[name] += int(ours[name].sum())
    return positives


# -- the synthetic world ----------------------------------------------------------------------------
@pytest.mark.oracle
def test_field_rule_equals_the_devkit_on_the_synthetic_world(synth_root):
    positives = assert_equal_to_devkit(synth_root, SYNTH, DEFAULT_CLASSES, GridConfig())
    assert all(positives[name] > 0 for name in DEFAULT_CLASSES), positives  # every class is exercised


@pytest.mark.oracle
def test_field_rule_equals_the_devkit_on_a_grid_longer_than_wide(synth_root):
    # H != W and dx != dy: the patch's height is the forward extent, the canvas (H, W).
    grid = GridConfig((-40.0, 40.0, 0.5), (-25.0, 25.0, 0.25))
    positives = assert_equal_to_devkit(synth_root, SYNTH, DEFAULT_CLASSES, grid)
    assert all(positives[name] > 0 for name in DEFAULT_CLASSES), positives


# -- hand-made boxes and polygons ------------------------------------------------------------------------
def _yaw_q(deg: float) -> list:
    half = np.radians(deg) / 2
    return [float(np.cos(half)), 0.0, 0.0, float(np.sin(half))]


def _tilted_q(yaw: float, pitch: float, roll: float) -> list:
    """wxyz of Rz(yaw) Ry(pitch) Rx(roll), degrees (independent of laptnet's geometry code)."""
    from pyquaternion import Quaternion

    q = (Quaternion(axis=[0, 0, 1], degrees=yaw) * Quaternion(axis=[0, 1, 0], degrees=pitch)
         * Quaternion(axis=[1, 0, 0], degrees=roll))
    return [float(v) for v in q.elements]


@pytest.fixture(scope="module")
def handmade_root(tmp_path_factory):
    """The hand-made dataset, its four samples' LIDAR_TOP poses near (500, 200) (yaw 0; 90; 45; a
    tilted 30), boxes at cell corners, on a cell centre and turned 45 degrees, and a map with
    polygons at cell corners, holes, overlaps and an invalid walkway."""
    root = make_dataset(tmp_path_factory.mktemp("field") / "handmade")
    set_ego_pose(root, "ep_scene-0002_lk0", [500.0, 200.0, 0.0], _yaw_q(90))
    set_ego_pose(root, "ep_scene-0002_lk1", [503.5, 201.0, 0.0], _yaw_q(45))
    set_ego_pose(root, "ep_scene-0001_lk1", [498.25, 199.75, 0.0], _tilted_q(30, 3, -2))
    s2 = np.sqrt(2.0)
    for sample in ("scene-0001_k0", "scene-0001_k1", "scene-0002_k0", "scene-0002_k1"):
        add_boxes(root, sample, [
            ("vehicle.car", [506.0, 198.0, 0.8], [2.0, 4.0, 1.6], [1.0, 0.0, 0.0, 0.0]),  # corners at cell corners
            ("vehicle.truck", [490.0, 205.0, 1.5], [2 * s2, 2 * s2, 3.0], _yaw_q(45)),  # corners at cell corners
            ("vehicle.bus.rigid", [485.3, 190.1, 1.5], [2.5, 11.0, 3.0], _yaw_q(45)),
            ("human.pedestrian.adult", [500.75, 203.25, 0.9], [0.5, 1.0, 1.8], [1.0, 0.0, 0.0, 0.0]),  # ties
            ("human.pedestrian.child", [510.0, 210.0, 0.6], [0.5, 0.5, 1.2], _yaw_q(45)),
            ("movable_object.trafficcone", [495.1, 195.1, 0.4], [0.3, 0.3, 0.8], _yaw_q(45)),
            ("movable_object.barrier", [547.0, 200.0, 0.5], [0.5, 2.5, 1.0], _yaw_q(90)),  # across the far edge
            ("vehicle.car", [800.0, 200.0, 0.8], [2.0, 4.0, 1.6], [1.0, 0.0, 0.0, 0.0]),  # off the grid
        ])
    box = shapely.box
    diamond = shapely.Polygon([(520, 200), (525, 205), (520, 210), (515, 205)])  # 45 degrees, corners on corners
    write_map(root, {
        "drivable_area": [
            [shapely.Polygon(box(470, 185, 530, 215).exterior, [box(495, 198, 505, 202).exterior.coords]),
             diamond],
            [box(497, 190, 503, 199)],  # a later record over the first one's hole
            [box(440, 150, 460, 250)],  # across the patch's edge
        ],
        "walkway": [
            box(470, 215, 530, 218),
            shapely.Polygon(box(480, 220, 500, 240).exterior, [box(485, 225, 495, 235).exterior.coords]),
            box(487, 227, 493, 233),  # inside the previous one's hole, drawn after it
            shapely.Polygon([(505, 180), (515, 190), (515, 180), (505, 190)]),  # invalid (a bow tie): skipped
            shapely.affinity.rotate(box(530, 170, 540, 175), 45, origin=(535, 172.5)),
            box(900, 900, 910, 910),  # far away
        ],
    })
    return root


@pytest.mark.oracle
def test_field_rule_equals_the_devkit_on_handmade_boxes_and_polygons(handmade_root):
    classes = ("vehicle", "human", "movable_object", "drivable_area", "walkway")
    for grid in (GridConfig(), GridConfig((-30.0, 30.0, 0.25), (-22.0, 22.0, 0.5))):
        positives = assert_equal_to_devkit(handmade_root, VERSION, classes, grid)
        assert all(positives[name] > 0 for name in classes), positives


def test_boxes_and_maps_by_hand(handmade_root):
    """The rule's meaning, stated by hand (no devkit): yaw-0 ego at (500, 200), 0.5 m cells, so a
    point's indices are ``(x + 50) / 0.5`` and ``(y + 50) / 0.5``; cv2 fills edges inclusive."""
    ds = NuScenesDataset(handmade_root, VERSION)
    grids = sample_grids(ds, ds.sample("scene-0001_k0"), ("vehicle", "human", "walkway"), GridConfig(),
                         raster_rule="field")
    ii, jj = np.mgrid[:200, :200]
    # The car at ego (6, -2), 4 m along x, 2 m wide: x 4..8 -> rows 108..116, y -3..-1 -> columns 94..98;
    # handmade.py's own car at ego (10, 0): x 8..12 -> rows 116..124, y -1..1 -> columns 98..102.
    car = (ii >= 108) & (ii <= 116) & (jj >= 94) & (jj <= 98) | (ii >= 116) & (ii <= 124) & (jj >= 98) & (jj <= 102)
    assert (grids["vehicle"][100:130, 90:106] == car[100:130, 90:106]).all()
    # The 45-degree truck at ego (-10, 5) (row 80, column 110): a diamond of half-diagonal 2 m = 4 cells.
    truck = np.abs(ii - 80) + np.abs(jj - 110) <= 4
    assert (grids["vehicle"][74:87, 104:117] == truck[74:87, 104:117]).all()
    # The pedestrian at ego (0.75, 3.25), 1 m x 0.5 m: x 0.25..1.25 -> 100.5..102.5, which numpy rounds
    # half to even (rows 100..102); y 3..3.5 -> columns 106..107.
    ped = np.argwhere(grids["human"][95:106, 100:115]) + [95, 100]  # (handmade.py's own ped is at row 110)
    assert ped.min(axis=0).tolist() == [100, 106] and ped.max(axis=0).tolist() == [102, 107]
    # The walkway box(470, 215, 530, 218): ego x -30..30 -> rows 40..160; y 15..18 -> before the flip
    # columns (50 - y) / 0.5 = 64..70, after it j = 199 - c = 129..135. So the field's map cells sit one
    # column right of its box cells (a map column j samples y = ymin + (j + 1) dy, a box column y = ymin + j dy).
    walk = np.argwhere(grids["walkway"][:, 120:138]) + [0, 120]
    assert walk.min(axis=0).tolist() == [40, 129] and walk.max(axis=0).tolist() == [160, 135]


def test_invalid_drivable_polygon_that_geos_refuses_is_clipped_repaired():
    # The devkit raises (GEOS TopologyException) on this one; the field rule clips its make_valid repair.
    bow = shapely.Polygon([(0, -10), (10, 0), (10, -10), (0, 0)])  # a bow tie crossing at (5, -5)
    grid = GridConfig((-20.0, 20.0, 1.0), (-20.0, 20.0, 1.0))
    got = field.map_grid([bow], (0.0, 0.0), 0.0, grid)
    want = field.map_grid([shapely.make_valid(bow)], (0.0, 0.0), 0.0, grid)
    assert got.any() and (got == want).all()


def test_polygon_touching_the_patch_along_an_edge_paints_nothing():
    # Its clip is a LineString, on which the devkit's mask_for_polygons raises AttributeError.
    touching = shapely.box(-10.0, 10.0, 10.0, 20.0)  # its lower edge is the patch's upper edge
    inside = shapely.box(-2.0, -2.0, 2.0, 2.0)
    mask = field.map_mask([touching, inside], (0.0, 0.0, 20.0, 20.0), 0.0, (20, 20))
    assert (mask == field.map_mask([inside], (0.0, 0.0, 20.0, 20.0), 0.0, (20, 20))).all() and mask.sum() == 25


def test_map_mask_is_cell_corner_sampling_with_inclusive_edges():
    # At patch angle 0, row r samples v = -h/2 + r h/rows and column k u = -w/2 + k w/cols.
    mask = field.map_mask([shapely.box(2.0, 3.0, 4.0, 5.0)], (0.0, 0.0, 20.0, 10.0), 0.0, (20, 10))
    rows, cols = np.nonzero(mask)
    assert sorted(set(rows.tolist())) == list(range(13, 16)) and sorted(set(cols.tolist())) == list(range(7, 10))


# -- the option -------------------------------------------------------------------------------------
def test_field_rule_refuses_a_grid_not_centred_on_the_ego():
    with pytest.raises(LaptnetError, match="--raster-rule field: needs a grid centred on the ego"):
        field.check_grid(GridConfig((-20.0, 60.0, 0.5), (-50.0, 50.0, 0.5)))
    with pytest.raises(LaptnetError, match="--raster-rule field"):
        field.check_grid(GridConfig((-50.0, 50.0, 0.5), (-40.0, 50.0, 0.5)))
    field.check_grid(GridConfig((-30.0, 30.0, 0.25), (-20.0, 20.0, 0.5)))


def test_gen_gt_field_writes_the_rule_into_the_manifest(handmade_root, tmp_path, capsys):
    from laptnet_cli.cli import main
    from laptnet_cli.gt.format import GroundTruth

    args = ["gen-gt", "--dataroot", str(handmade_root), "--version", VERSION, "--workers", "1",
            "--classes", "vehicle,drivable_area"]
    main([*args, "--out", str(tmp_path / "exact")])
    main([*args, "--out", str(tmp_path / "field"), "--raster-rule", "field"])
    exact, fld = GroundTruth.open(tmp_path / "exact"), GroundTruth.open(tmp_path / "field")
    assert "raster_rule" not in json.loads((tmp_path / "exact" / "manifest.json").read_text())
    assert exact.raster_rule == "exact" and fld.manifest["raster_rule"] == "field" and fld.raster_rule == "field"
    ds = NuScenesDataset(handmade_root, VERSION)
    for token in fld.tokens:
        want = sample_grids(ds, ds.sample(token), ("vehicle", "drivable_area"), GridConfig(), raster_rule="field")
        got = fld.grids(token)
        assert all((got[c] == want[c]).all() for c in want)
    # Another rule in the same folder is another setting: refused without --overwrite.
    capsys.readouterr()
    with pytest.raises(SystemExit) as exc:
        main([*args, "--out", str(tmp_path / "exact"), "--raster-rule", "field"])
    assert exc.value.code == 2 and "raster_rule" in capsys.readouterr().err


@pytest.mark.parametrize("extra, message", [
    (["--raster-rule", "lss"], "--raster-rule: expected exact or field, got 'lss'"),
    (["--raster-rule", "field", "--xbound", "0", "100", "0.5"], "--raster-rule field: needs a grid centred"),
])
def test_gen_gt_bad_raster_rule_is_one_line(handmade_root, tmp_path, capsys, extra, message):
    from laptnet_cli.cli import main

    with pytest.raises(SystemExit) as exc:
        main(["gen-gt", "--dataroot", str(handmade_root), "--version", VERSION, "--out", str(tmp_path / "o"), *extra])
    err = capsys.readouterr().err.strip()
    assert exc.value.code == 2 and message in err and len(err.splitlines()) == 1
    assert not (tmp_path / "o").exists()


def test_reader_refuses_an_unknown_raster_rule(handmade_root, tmp_path):
    from laptnet_cli.cli import main
    from laptnet_cli.gt.format import GroundTruth

    out = tmp_path / "gt"
    main(["gen-gt", "--dataroot", str(handmade_root), "--version", VERSION, "--out", str(out), "--workers", "1",
          "--classes", "vehicle"])
    manifest = json.loads((out / "manifest.json").read_text())
    manifest["raster_rule"] = "lss"
    (out / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(LaptnetError, match="key 'raster_rule': unknown 'lss'"):
        GroundTruth.open(out)


def test_eval_refuses_a_checkpoint_trained_on_the_other_rule(train_inputs, trained_run, tmp_path, capsys):
    from laptnet_cli.cli import main

    field_gt = tmp_path / "gt-field"
    main(["gen-gt", "--dataroot", str(train_inputs["root"]), "--version", SYNTH, "--out", str(field_gt),
          "--xbound", "-32", "32", "1", "--ybound", "-32", "32", "1", "--workers", "1", "--raster-rule", "field"])
    capsys.readouterr()
    with pytest.raises(SystemExit) as exc:
        main(["eval", "--dataroot", str(train_inputs["root"]), "--version", SYNTH, "--gt", str(field_gt),
              "--depth", str(train_inputs["depth"]), "--checkpoint", str(trained_run / "best.pt")])
    err = capsys.readouterr().err.strip()
    assert exc.value.code == 2 and len(err.splitlines()) == 1
    assert "trained on 'exact' labels" in err and "'field'" in err
