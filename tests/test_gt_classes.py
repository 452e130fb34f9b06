"""Class definitions of gen-gt (spec §3): the nuScenes detection classes against the devkit's table,
unions and the bevfusion preset with the manifest's class_definitions, map versions, missing and
empty layers, train's warning for a class without positives, and the consumers (train, eval, viz,
coverage, verify) on GT of such classes."""

from __future__ import annotations

import json

import pytest

from gt_oracle import assert_grid_equal, expected_grids, raw_tables
from handmade import make_dataset, write_map
from laptnet_cli.cli import main
from laptnet_cli.conventions import (
    DETECTION_CLASSES,
    box_class_categories,
    category_matches,
    check_class_definitions,
    class_definitions,
)
from laptnet_cli.errors import LaptnetError
from laptnet_cli.gt.format import GroundTruth
from laptnet_cli.nuscenes.maps import MapExpansion
from oracles import require

SYNTH = "v1.0-synth"
GRID = ["--xbound", "-32", "32", "1", "--ybound", "-32", "32", "1"]

#: Every category name of nuScenes: the 23 of v1.0 (the devkit table's 14 keys, their siblings
#: that map to no detection class) and the 9 more of nuScenes-lidarseg; plus made-up deeper names.
CATEGORIES = (
    "animal", "human.pedestrian.adult", "human.pedestrian.child", "human.pedestrian.construction_worker",
    "human.pedestrian.personal_mobility", "human.pedestrian.police_officer", "human.pedestrian.stroller",
    "human.pedestrian.wheelchair", "movable_object.barrier", "movable_object.debris",
    "movable_object.pushable_pullable", "movable_object.trafficcone", "static_object.bicycle_rack", "vehicle.bicycle",
    "vehicle.bus.bendy", "vehicle.bus.rigid", "vehicle.car", "vehicle.construction", "vehicle.emergency.ambulance",
    "vehicle.emergency.police", "vehicle.motorcycle", "vehicle.trailer", "vehicle.truck",
    # nuScenes-lidarseg
    "noise", "flat.driveable_surface", "flat.other", "flat.sidewalk", "flat.terrain", "static.manmade",
    "static.other", "static.vegetation", "vehicle.ego",
    # not nuScenes names: a prefix match would take them, the table does not
    "vehicle.car.taxi", "human.pedestrian", "vehicle.bus", "movable_object.trafficcone.tall",
)


def devkit(module: str):
    """An oracle module of the devkit (:func:`oracles.require`: a failure under CI, a skip elsewhere)."""
    return require(module)


@pytest.mark.oracle
def test_detection_classes_equal_the_devkit_table_for_every_category():
    utils = devkit("nuscenes.eval.detection.utils")
    from laptnet_cli.synth import writer

    names = set(CATEGORIES) | {c[0] for c in writer.CATEGORIES}
    assert len(names) == len(CATEGORIES)  # the synthetic world's table is nuScenes' 23
    for category in sorted(names):
        want = utils.category_to_detection_name(category)
        got = [d for d in DETECTION_CLASSES if category_matches(category, box_class_categories(d))]
        assert got == ([want] if want else []), (category, got, want)
    assert sorted({utils.category_to_detection_name(c) for c in names} - {None}) == sorted(DETECTION_CLASSES)


@pytest.mark.oracle
def test_gen_gt_detection_classes_equal_the_raw_tables_by_the_devkit_table(synth_root, tmp_path):
    utils = devkit("nuscenes.eval.detection.utils")
    classes = list(DETECTION_CLASSES) + ["vehicle", "movable_object", "bike=bicycle+motorcycle"]
    main(["gen-gt", "--dataroot", str(synth_root), "--version", SYNTH, "--out", str(tmp_path / "gt"), *GRID,
          "--classes", ",".join(classes), "--workers", "1"])
    gt = GroundTruth.open(tmp_path / "gt")
    defs = json.loads((tmp_path / "gt" / "manifest.json").read_text())["class_definitions"]
    assert defs["bus"] == {"kind": "box", "categories": ["vehicle.bus.bendy", "vehicle.bus.rigid"]}
    assert defs["vehicle"] == {"kind": "box", "categories": ["vehicle.*"]}
    assert defs["bike"] == {"kind": "box", "categories": ["vehicle.bicycle", "vehicle.motorcycle"]}
    names = [n.partition("=")[0] for n in classes]
    box_classes = {d: (lambda c, d=d: utils.category_to_detection_name(c) == d) for d in DETECTION_CLASSES}
    box_classes["vehicle"] = lambda c: c.split(".")[0] == "vehicle"
    box_classes["movable_object"] = lambda c: c.split(".")[0] == "movable_object"
    box_classes["bike"] = lambda c: utils.category_to_detection_name(c) in ("bicycle", "motorcycle")
    tables = raw_tables(synth_root, SYNTH)
    positives = dict.fromkeys(names, 0)
    for token, grids in gt:
        expect = expected_grids(synth_root, token, gt.grid, version=SYNTH, layers=(), tables=tables,
                                box_classes=box_classes)
        for name in names:
            assert_grid_equal(grids[name], expect, name, token)
            positives[name] += int(grids[name].sum())
    assert all(positives[n] > 0 for n in ("car", "truck", "pedestrian", "traffic_cone", "barrier", "bike")), positives


def test_unions_equal_the_or_of_their_parts(synth_root, tmp_path):
    classes = ["road_segment", "lane", "drivable_area=road_segment+lane", "road_divider", "lane_divider", "divider",
               "car", "truck", "bus", "big=car+truck+bus", "curbside=walkway+lane_divider"]
    for rule in ("exact", "field"):
        out = tmp_path / rule
        grid = GRID if rule == "exact" else ["--xbound", "-32", "32", "1", "--ybound", "-32", "32", "1"]
        main(["gen-gt", "--dataroot", str(synth_root), "--version", SYNTH, "--out", str(out), *grid,
              "--classes", ",".join(classes), "--raster-rule", rule, "--workers", "1"])
        for _, g in GroundTruth.open(out):
            assert (g["drivable_area"] == (g["road_segment"] | g["lane"])).all()
            assert (g["divider"] == (g["road_divider"] | g["lane_divider"])).all()
            assert (g["big"] == (g["car"] | g["truck"] | g["bus"])).all()
        parts = GroundTruth.open(out)
        walk = tmp_path / f"walk-{rule}"
        main(["gen-gt", "--dataroot", str(synth_root), "--version", SYNTH, "--out", str(walk), *grid,
              "--classes", "walkway", "--raster-rule", rule, "--workers", "1"])
        for token, g in GroundTruth.open(walk):
            assert (parts.grids(token)["curbside"] == (g["walkway"] | parts.grids(token)["lane_divider"])).all()
        defs = json.loads((out / "manifest.json").read_text())["class_definitions"]
        assert defs["drivable_area"] == {"kind": "map", "layers": ["road_segment", "lane"]}
        assert defs["curbside"] == {"kind": "map", "layers": ["walkway", "lane_divider"]}
        assert defs["big"] == {"kind": "box", "categories": ["vehicle.car", "vehicle.truck", "vehicle.bus.bendy",
                                                             "vehicle.bus.rigid"]}


def test_bevfusion_preset_gives_its_six_classes(synth_root, tmp_path, capfd):
    main(["gen-gt", "--dataroot", str(synth_root), "--version", SYNTH, "--out", str(tmp_path / "gt"), *GRID,
          "--classes", "bevfusion", "--workers", "1"])
    manifest = json.loads((tmp_path / "gt" / "manifest.json").read_text())
    assert manifest["classes"] == ["drivable_area", "ped_crossing", "walkway", "stop_line", "carpark_area", "divider"]
    assert manifest["class_definitions"] == {
        "drivable_area": {"kind": "map", "layers": ["road_segment", "lane"]},
        "ped_crossing": {"kind": "map", "layers": ["ped_crossing"]},
        "walkway": {"kind": "map", "layers": ["walkway"]},
        "stop_line": {"kind": "map", "layers": ["stop_line"]},
        "carpark_area": {"kind": "map", "layers": ["carpark_area"]},
        "divider": {"kind": "map", "layers": ["road_divider", "lane_divider"]},
    }
    assert manifest["line_width"] == 1.0
    err = capfd.readouterr().err
    # the synthetic maps' stop_line is [] in every location: a warning at gen-gt, once
    assert err.count("warning: map layer 'stop_line' has no record in the maps of") == 1, err
    assert "road_divider" not in err.split("warning")[-1].split("\n")[0]
    check_class_definitions(manifest["class_definitions"], manifest["classes"], "m")
    # the empty class is all zero; the others are drawn (the car park is out of this small grid's reach)
    sums = dict.fromkeys(manifest["classes"], 0)
    for _, g in GroundTruth.open(tmp_path / "gt"):
        for name in sums:
            sums[name] += int(g[name].sum())
    assert sums["stop_line"] == 0 and all(sums[n] for n in ("drivable_area", "ped_crossing", "walkway", "divider"))


@pytest.mark.parametrize("items, message", [
    (["x=car+lane"], "'x=car+lane' mixes box classes and map layers"),
    (["x=car+nope"], "unknown class or map layer 'nope' in 'x=car+nope'"),
    (["=car"], "expected NAME=A+B+..., got '=car'"),
    (["x="], "expected NAME=A+B+..., got 'x='"),
    (["bevfusion", "walkway"], "duplicate class 'walkway'"),
    (["bevfusion=car"], "'bevfusion' is a preset"),
    ([], "at least one class"),
])
def test_bad_class_definitions(items, message):
    with pytest.raises(LaptnetError, match=message.replace("+", r"\+").replace(".", r"\.")):
        class_definitions(items)


def test_check_class_definitions_refuses_what_gen_gt_would_not_write():
    good = class_definitions(["car", "divider", "vehicle"])
    check_class_definitions(good, ["car", "divider", "vehicle"], "m.json")
    for bad, message in [
        ({**good, "extra": {"kind": "map", "layers": ["lane"]}}, "defines"),
        ({**good, "car": {"kind": "box", "categories": ["vehicle.carx"]}}, "unknown categories"),
        ({**good, "divider": {"kind": "map", "layers": ["road_dividerx"]}}, "unknown map layer"),
        ({**good, "car": {"kind": "map"}}, "must be"),
        ({**good, "car": {"kind": "box", "categories": []}}, "must be"),
    ]:
        with pytest.raises(LaptnetError, match=message):
            check_class_definitions(bad, ["car", "divider", "vehicle"], "m.json")


# -- map versions, missing and empty layers ---------------------------------------------------------------
@pytest.fixture
def small_world(tmp_path):
    import shapely

    root = make_dataset(tmp_path / "handmade")
    path = write_map(root, {"walkway": [shapely.box(480, 190, 520, 210)],
                            "road_divider": [shapely.LineString([(470, 200), (530, 200)])]})
    return root, path


def _gen_gt(root, out, *extra):
    import subprocess
    import sys

    return subprocess.run([sys.executable, "-m", "laptnet_cli", "gen-gt", "--dataroot", str(root), "--version",
                           "v1.0-handmade", "--out", str(out), *extra], capture_output=True, text=True, timeout=120)


@pytest.mark.parametrize("version", ["1.2", "1.0", None])
def test_a_map_expansion_older_than_1_3_is_refused_in_one_line(small_world, tmp_path, version):
    root, path = small_world
    data = json.loads(path.read_text())
    if version is None:
        del data["version"]  # the devkit reads a missing key as 1.0
    else:
        data["version"] = version
    path.write_text(json.dumps(data))
    with pytest.raises(LaptnetError, match="older than 1.3"):
        MapExpansion(path)
    proc = _gen_gt(root, tmp_path / "gt", "--classes", "walkway")
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == 2 and len(lines) == 1, proc.stderr
    assert str(path) in lines[0] and "download the nuScenes map expansion v1.3" in lines[0], lines
    assert not (tmp_path / "gt").exists()


def test_a_newer_map_version_is_read(small_world):
    _, path = small_world
    data = json.loads(path.read_text())
    data["version"] = "1.10"  # numerically newer (the devkit's string comparison would refuse it)
    path.write_text(json.dumps(data))
    assert MapExpansion(path).version == "1.10"


def test_a_layer_the_map_lacks_is_an_error(small_world, tmp_path):
    root, path = small_world
    data = json.loads(path.read_text())
    del data["lane_divider"]
    path.write_text(json.dumps(data))
    proc = _gen_gt(root, tmp_path / "gt", "--classes", "divider")
    assert proc.returncode == 2 and proc.stderr.strip().count("\n") == 0, proc.stderr
    assert f"{path}: map has no line layer 'lane_divider'" in proc.stderr
    assert not (tmp_path / "gt").exists()


def test_an_empty_layer_is_a_warning_and_a_broken_line_an_error(small_world, tmp_path):
    root, path = small_world
    proc = _gen_gt(root, tmp_path / "gt", "--classes", "walkway,divider,stop_line")
    assert proc.returncode == 0, proc.stderr
    warnings = [line for line in proc.stderr.splitlines() if line.startswith("warning:")]
    assert len(warnings) == 2, proc.stderr
    assert "'lane_divider'" in warnings[0] and "class divider" in warnings[0]
    assert "'stop_line'" in warnings[1] and "singapore-onenorth" in warnings[1]
    data = json.loads(path.read_text())
    data["line"][0]["node_tokens"] = data["line"][0]["node_tokens"][:1]
    path.write_text(json.dumps(data))
    proc = _gen_gt(root, tmp_path / "gt2", "--classes", "road_divider")
    assert proc.returncode == 2 and "has a single node" in proc.stderr and proc.stderr.strip().count("\n") == 0


# -- the consumers, on GT of such classes ----------------------------------------------------------------
def test_train_warns_of_a_class_without_positives_and_consumers_take_any_classes(synth_root, train_inputs, tmp_path,
                                                                                 tmp_path_factory, capfd):
    gt = tmp_path / "gt"
    classes = "car,pedestrian,stop_line,divider,drivable_area=road_segment+lane,lane,walkway,ped_crossing,vehicle," \
              "truck,bus,barrier,traffic_cone,carpark_area"
    main(["gen-gt", "--dataroot", str(synth_root), "--version", SYNTH, "--out", str(gt), *GRID,
          "--classes", classes, "--workers", "1"])
    names = [c.partition("=")[0] for c in classes.split(",")]
    capfd.readouterr()
    base = ["--dataroot", str(synth_root), "--version", SYNTH, "--gt", str(gt)]
    run = tmp_path / "pp"
    main(["train", *base, "--out", str(run), "--model", "pointpillars", "--channels", "8", "--decoder-width", "8",
          "--classes", ",".join(names), "--steps", "2", "--val-every", "2", "--workers", "0"])
    err = capfd.readouterr().err
    warned = [line.split("'")[1] for line in err.splitlines() if line.startswith("warning: --classes:")]
    reader = GroundTruth.open(gt)  # the classes without a positive training cell, counted on unpacked grids
    train_sums = dict.fromkeys(names, 0)
    for token, grids in reader:
        if reader.meta(token)["split"] == "train":
            for name in names:
                train_sums[name] += int(grids[name].sum())
    assert "stop_line" in warned and warned == [n for n in names if train_sums[n] == 0], (warned, train_sums)
    assert "has no positive cell in the 8 training samples (split 'train')" in err
    elsewhere = tmp_path_factory.mktemp("consumers")
    report, pred = elsewhere / "r.json", elsewhere / "pred"
    main(["eval", *base, "--checkpoint", str(run), "--report", str(report), "--workers", "0",
          "--save-predictions", str(pred)])
    assert list(json.loads(report.read_text())["rows"][0]["classes"]) == names
    main(["score", "--gt", str(gt), "--pred", str(pred), "--dataroot", str(synth_root), "--version", SYNTH,
          "--split", "val", "--report", str(elsewhere / "s.json")])
    assert list(json.loads((elsewhere / "s.json").read_text())["rows"][0]["classes"]) == names
    main(["viz", *base, "--checkpoint", str(run / "best.pt"), "--out", str(elsewhere / "viz"), "--split", "val",
          "--limit", "1"])
    assert list((elsewhere / "viz").glob("*.png"))
    main(["coverage", "--dataroot", str(synth_root), "--version", SYNTH, "--depth", str(train_inputs["depth"]),
          "--gt", str(gt), "--out", str(elsewhere / "cov"), "--workers", "1"])
    reached = json.loads((elsewhere / "cov" / "manifest.json").read_text())["reached"]
    assert "stop_line" not in reached and {"divider", "car", "drivable_area"} <= set(reached)  # no GT cell: left out
    main(["verify", str(pred)])
    main(["verify", str(gt)])
    manifest = json.loads((gt / "manifest.json").read_text())
    manifest["class_definitions"]["car"] = {"kind": "box", "categories": ["vehicle.cars"]}
    (gt / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(SystemExit):
        main(["verify", str(gt)])
    said = capfd.readouterr()
    assert "class_definitions['car'] names unknown categories ['vehicle.cars']" in said.out + said.err
