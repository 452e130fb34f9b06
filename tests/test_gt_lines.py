"""Line classes (road_divider, lane_divider, divider): the exact rule against a slow per-cell distance
loop, gen-gt's exact grids against the raw map JSON, and the field rule against the devkit's
``get_map_mask`` (the oracle) on the synthetic world and on hand-made lines.

Where the devkit's ``mask_for_lines`` iterates a MultiLineString itself (a TypeError under shapely 2),
the devkit tests patch only that iteration, over ``.geoms``, and count how often it was needed.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import shapely

from handmade import VERSION, make_dataset, set_ego_pose, write_map
from laptnet_cli.conventions import GridConfig
from laptnet_cli.gt.format import GroundTruth
from laptnet_cli.gt.lines import line_cells
from laptnet_cli.gt.targets import sample_grids
from laptnet_cli.nuscenes import NuScenesDataset
from oracles import require

SYNTH = "v1.0-synth"
LINES = ("road_divider", "lane_divider", "divider")


def devkit(module: str):
    """An oracle module of the devkit (:func:`oracles.require`: a failure under CI, a skip elsewhere)."""
    return require(module)


# -- the rule itself, against a per-cell loop ------------------------------------------------------------
def slow_line_grid(lines, grid: GridConfig, width: float) -> np.ndarray:
    """The rule cell by cell: centre within width / 2 of any line (shapely distance, one cell at a time)."""
    (x0, _, dx), (y0, _, dy) = grid.xbound, grid.ybound
    out = np.zeros((grid.H, grid.W), dtype=bool)
    geoms = [shapely.LineString(line) for line in lines]
    for i in range(grid.H):
        for j in range(grid.W):
            centre = shapely.Point(x0 + (i + 0.5) * dx, y0 + (j + 0.5) * dy)
            out[i, j] = any(g.distance(centre) <= width / 2 for g in geoms)
    return out


HAND_LINES = [
    [(-12.0, 0.75), (15.0, 0.75)],  # straight along x, leaving the grid at both ends, centres at exactly w/2
    [(0.25, -20.0), (0.25, 3.0), (5.0, 9.3)],  # along y from beyond the grid, then a bend
    [(-3.0, -3.0), (3.0, -3.0), (3.0, 3.0), (-3.0, 3.0), (-3.0, -3.0)],  # a closed ring
    [(-7.3, 8.1), (6.2, -6.6), (6.2, -6.6), (9.9, 11.7)],  # diagonal, a repeated node, an acute turn
    [(11.0, 30.0), (40.0, 31.0)],  # wholly off the grid
    [(8.0, 14.0), (30.0, 14.2)],  # beyond the grid's edge by less than w / 2 for the wider widths
]


@pytest.mark.parametrize("width", [0.3, 0.5, 1.0, 1.5, 2.5])
def test_exact_line_rule_equals_a_slow_distance_loop(width):
    grid = GridConfig((-10.0, 10.0, 0.5), (-8.0, 13.5, 0.5))  # not square, not centred
    vertices = np.concatenate([np.asarray(line, dtype=float) for line in HAND_LINES])
    label = np.repeat(np.arange(len(HAND_LINES)), [len(line) for line in HAND_LINES])
    layer = np.array([0, 1, 1, 0, 1, 0])[label]
    got = line_cells(vertices, label, layer, 2, grid, width).reshape(2, grid.H, grid.W)
    for c in range(2):
        want = slow_line_grid([line for k, line in enumerate(HAND_LINES) if [0, 1, 1, 0, 1, 0][k] == c], grid, width)
        assert want.any() and (got[c] == want).all(), (width, c, np.argwhere(got[c] != want)[:5].tolist())


def test_exact_line_rule_on_rotated_random_lines_and_fine_cells():
    rng = np.random.default_rng(3)
    grid = GridConfig((-6.0, 6.0, 0.25), (-5.0, 5.0, 0.2))
    lines = [rng.uniform(-9, 9, (int(rng.integers(2, 6)), 2)) for _ in range(7)]
    vertices = np.concatenate(lines)
    label = np.repeat(np.arange(len(lines)), [len(x) for x in lines])
    got = line_cells(vertices, label, np.zeros(len(vertices), dtype=int), 1, grid, 0.7).reshape(grid.H, grid.W)
    assert (got == slow_line_grid(lines, grid, 0.7)).all()


def test_no_line_and_a_point_line():
    grid = GridConfig((-2.0, 2.0, 1.0), (-2.0, 2.0, 1.0))
    assert not line_cells(np.zeros((0, 2)), np.zeros(0), np.zeros(0), 1, grid, 1.0).any()
    one = line_cells(np.array([[0.5, 0.5]]), np.array([0]), np.array([0]), 1, grid, 1.0).reshape(4, 4)
    assert np.argwhere(one).tolist() == [[2, 2]]  # the centre (0.5, 0.5) itself; its neighbours are 1 m away


# -- gen-gt on the synthetic world: exact rule against the raw map JSON -------------------------------------
def _raw_line_grids(root: Path, version: str, grid: GridConfig, width: float) -> dict:
    """Per sample token, per line layer, the rule from the raw JSON: LIDAR_TOP ego pose (yaw only, by
    pyquaternion), each record's line_token -> node_tokens -> x, y; shapely distance at every cell centre."""
    from pyquaternion import Quaternion

    t = {n: json.loads((root / version / f"{n}.json").read_text())
         for n in ("sample", "sample_data", "ego_pose", "calibrated_sensor", "sensor", "scene", "log")}
    channel = {s["token"]: s["channel"] for s in t["sensor"]}
    calib = {c["token"]: channel[c["sensor_token"]] for c in t["calibrated_sensor"]}
    pose = {p["token"]: p for p in t["ego_pose"]}
    location = {s["token"]: next(g["location"] for g in t["log"] if g["token"] == s["log_token"]) for s in t["scene"]}
    xs = grid.xbound[0] + (np.arange(grid.H) + 0.5) * grid.xbound[2]
    ys = grid.ybound[0] + (np.arange(grid.W) + 0.5) * grid.ybound[2]
    centres = shapely.points(*np.meshgrid(xs, ys, indexing="ij"))
    maps, out = {}, {}
    for sample in t["sample"]:
        sd = next(d for d in t["sample_data"] if d["sample_token"] == sample["token"] and d["is_key_frame"]
                  and calib[d["calibrated_sensor_token"]] == "LIDAR_TOP")
        p = pose[sd["ego_pose_token"]]
        q = Quaternion(p["rotation"])
        yaw = np.arctan2(q.rotation_matrix[1, 0], q.rotation_matrix[0, 0])
        rot = Quaternion(axis=[0, 0, 1], angle=yaw).inverse.rotation_matrix[:2, :2]
        loc = location[sample["scene_token"]]
        if loc not in maps:
            maps[loc] = json.loads((root / "maps" / "expansion" / f"{loc}.json").read_text())
        m = maps[loc]
        node = {n["token"]: (n["x"], n["y"]) for n in m["node"]}
        line = {r["token"]: r["node_tokens"] for r in m["line"]}
        grids, dists = {}, {}
        reach = np.hypot(max(map(abs, grid.xbound[:2])), max(map(abs, grid.ybound[:2]))) + width
        for layer in ("road_divider", "lane_divider"):
            d = np.full(centres.shape, np.inf)
            for rec in m[layer]:
                xy = (np.array([node[k] for k in line[rec["line_token"]]]) - p["translation"][:2]) @ rot.T
                geom = shapely.LineString(xy)
                if geom.distance(shapely.Point(0, 0)) <= reach:  # a line farther away is far from every centre
                    d = np.minimum(d, shapely.distance(geom, centres))
            grids[layer], dists[layer] = d <= width / 2, d
        grids["divider"] = grids["road_divider"] | grids["lane_divider"]
        dists["divider"] = np.minimum(dists["road_divider"], dists["lane_divider"])
        out[sample["token"]] = grids, dists
    return out


@pytest.mark.parametrize("width", [1.0, 2.0])
def test_gen_gt_line_classes_equal_the_rule_from_the_raw_map(synth_root, tmp_path, width):
    from laptnet_cli.cli import main

    grid_args = ["--xbound", "-40", "40", "0.5", "--ybound", "-30", "30", "0.5"]
    main(["gen-gt", "--dataroot", str(synth_root), "--version", SYNTH, "--out", str(tmp_path / "gt"), *grid_args,
          "--classes", ",".join(LINES), "--line-width", str(width), "--workers", "1"])
    gt = GroundTruth.open(tmp_path / "gt")
    manifest = json.loads((tmp_path / "gt" / "manifest.json").read_text())
    assert manifest["line_width"] == width
    assert manifest["class_definitions"] == {"road_divider": {"kind": "map", "layers": ["road_divider"]},
                                             "lane_divider": {"kind": "map", "layers": ["lane_divider"]},
                                             "divider": {"kind": "map", "layers": ["road_divider", "lane_divider"]}}
    want = _raw_line_grids(Path(synth_root), SYNTH, gt.grid, width)
    positives = dict.fromkeys(LINES, 0)
    for token, grids in gt:
        expect, dist = want[token]
        for name in LINES:
            differ = grids[name] != expect[name]
            # two float64 evaluations of the pose differ by ~1e-13 m: only a centre at w/2 may flip
            assert (np.abs(dist[name][differ] - width / 2) < 1e-6).all(), (token, name, np.argwhere(differ)[:5])
            assert differ.sum() <= 4, (token, name, int(differ.sum()))
            positives[name] += int(grids[name].sum())
    assert all(positives[n] > 0 for n in LINES), positives


# -- the field rule against the devkit -------------------------------------------------------------------
@pytest.fixture
def devkit_lines(monkeypatch):
    """The devkit's NuScenesMap with only its MultiLineString iteration patched (over ``.geoms``);
    returns the number of times the patch was needed."""
    import cv2

    map_api = devkit("nuscenes.map_expansion.map_api")
    original = map_api.NuScenesMapExplorer.mask_for_lines
    used = {"multi": 0}

    def mask_for_lines(lines, mask):
        if lines.geom_type == "MultiLineString":  # devkit: `for line in lines` (TypeError under shapely 2)
            used["multi"] += 1
            for line in lines.geoms:
                cv2.polylines(mask, [np.asarray(list(line.coords), np.int32).reshape((-1, 2))], False, 1, 2)
            return mask
        return original(lines, mask)

    monkeypatch.setattr(map_api.NuScenesMapExplorer, "mask_for_lines", staticmethod(mask_for_lines))
    return map_api, used


def _compare_field_lines(root, version, grid, map_api) -> dict:
    nuscenes = devkit("nuscenes.nuscenes")
    common = devkit("nuscenes.eval.common.utils")
    from pyquaternion import Quaternion

    nusc = nuscenes.NuScenes(version, str(root), verbose=False)
    ds = NuScenesDataset(root, version)
    maps, positives = {}, dict.fromkeys(LINES, 0)
    (xmin, xmax, _), (ymin, ymax, _) = grid.xbound, grid.ybound
    for sample in ds.samples():
        ours = sample_grids(ds, sample, LINES, grid, raster_rule="field")
        rec = nusc.get("sample", sample.token)
        pose = nusc.get("ego_pose", nusc.get("sample_data", rec["data"]["LIDAR_TOP"])["ego_pose_token"])
        location = nusc.get("log", nusc.get("scene", rec["scene_token"])["log_token"])["location"]
        if location not in maps:
            maps[location] = map_api.NuScenesMap(str(root), location)
        yaw = common.quaternion_yaw(Quaternion(pose["rotation"]))
        patch = (pose["translation"][0], pose["translation"][1], xmax - xmin, ymax - ymin)
        mask = maps[location].get_map_mask(patch, yaw / np.pi * 180 - 90, ["road_divider", "lane_divider"],
                                           (grid.H, grid.W))
        mask = np.flip(mask, axis=-1).astype(bool)
        theirs = {"road_divider": mask[0], "lane_divider": mask[1], "divider": mask[0] | mask[1]}
        for name in LINES:
            differ = np.argwhere(ours[name] != theirs[name])
            assert not len(differ), f"{sample.token} {name}: {len(differ)} cells differ, e.g. {differ[:5].tolist()}"
            positives[name] += int(ours[name].sum())
    return positives


@pytest.mark.oracle
def test_field_line_rule_equals_the_devkit_on_the_synthetic_world(synth_root, devkit_lines):
    map_api, _ = devkit_lines
    for grid in (GridConfig(), GridConfig((-40.0, 40.0, 0.5), (-25.0, 25.0, 0.25))):
        positives = _compare_field_lines(synth_root, SYNTH, grid, map_api)
        assert all(positives[n] > 0 for n in LINES), positives


@pytest.fixture(scope="module")
def handmade_lines(tmp_path_factory):
    """The hand-made dataset with lines that the patch clips into several pieces (a U and a zigzag
    across its edge), a closed ring, a line with a repeated node and one far away."""
    root = make_dataset(tmp_path_factory.mktemp("lines") / "handmade")
    half = np.radians(30.0) / 2
    set_ego_pose(root, "ep_scene-0002_lk0", [500.0, 200.0, 0.0], [float(np.cos(half)), 0.0, 0.0, float(np.sin(half))])
    write_map(root, {
        "road_divider": [
            shapely.LineString([(540, 180), (560, 180), (560, 220), (540, 220)]),  # a U outside the patch's edge
            shapely.LineString([(470, 260), (480, 240), (490, 260), (500, 240), (510, 260)]),  # zigzag over y = 250
            shapely.LineString([(497.3, 198.2), (503.9, 198.2), (503.9, 198.2), (506.1, 205.7)]),
        ],
        "lane_divider": [
            shapely.LineString([(480, 180), (520, 180), (520, 220), (480, 220), (480, 180)]),  # a closed ring
            shapely.LineString([(900, 900), (910, 905)]),  # far away
        ],
    })
    return root


@pytest.mark.oracle
def test_field_line_rule_equals_the_devkit_on_lines_clipped_into_pieces(handmade_lines, devkit_lines):
    map_api, used = devkit_lines
    for grid in (GridConfig(), GridConfig((-30.0, 30.0, 0.25), (-22.0, 22.0, 0.5))):
        positives = _compare_field_lines(handmade_lines, VERSION, grid, map_api)
        assert all(positives[n] > 0 for n in LINES), positives
    assert used["multi"] > 0  # the MultiLineString path (the devkit's crash) was exercised


def test_field_lines_are_two_pixels_of_truncated_coordinates():
    """By hand: a horizontal line at local v = 0.3 m (canvas row 100.6, truncated to 100), yaw 90 so
    that local axes are global ones; cv2 thickness 2 paints rows 99..101 around row 100."""
    from laptnet_cli.gt import field

    grid = GridConfig()  # 200 x 200, 0.5 m
    # patch_angle = 90 - 90 = 0: local (u, v) = global (x - 500, y - 200); canvas col = (u + 50) * 2, row = (v + 50) * 2
    line = shapely.LineString([(480.0, 200.3), (520.0, 200.3)])
    mask = field.line_mask([line], (500.0, 200.0, 100.0, 100.0), 0.0, (200, 200))
    rows = np.flatnonzero(mask.any(axis=1))
    cols = np.flatnonzero(mask.any(axis=0))
    assert rows.tolist() == [99, 100, 101] and cols.min() == 59 and cols.max() == 141
    grid_mask = field.line_grid([line], (500.0, 200.0), np.pi / 2, grid)
    assert (grid_mask == np.flip(mask, axis=-1).astype(bool)).all()


def test_info_counts_the_line_layers_of_the_synthetic_maps(synth_root):
    """The synthetic world's dividers: a road divider per street piece, a lane divider on each side of
    it; `laptnet info` counts the records of line layers as it counts polygons."""
    from laptnet_cli.info import dataset_summary

    summary = dataset_summary(NuScenesDataset(synth_root, SYNTH))
    for location, layers in summary["maps"].items():
        assert "error" not in layers, (location, layers)
        assert layers["road_divider"] > 0 and layers["lane_divider"] == 2 * layers["road_divider"], layers
        assert layers["road_divider"] + layers.get("stop_line", 0) <= layers["road_segment"]
