"""The ground-truth oracle: expected grids computed from the raw JSON tables and map files only.

pyquaternion for the poses, the official devkit's ``Box`` for the box corners, shapely ``covers``
on every cell centre, never laptnet code. Tests that call :func:`expected_grids` carry the
``oracle`` marker: without the devkit they skip (``pytest -m "not oracle"`` deselects them).
"""

import json
from pathlib import Path

import numpy as np
import shapely
from pyquaternion import Quaternion

from handmade import VERSION as HANDMADE_VERSION
from oracles import require


def raw_tables(root, version):
    return {name: json.loads((Path(root) / version / f"{name}.json").read_text())
            for name in ("sample", "sample_data", "ego_pose", "calibrated_sensor", "sensor", "sample_annotation",
                         "instance", "category", "scene", "log")}


def expected_grids(root, sample_token, grid, min_visibility=0, version=HANDMADE_VERSION,
                   layers=("drivable_area", "walkway", "carpark_area"), tables=None, box_classes=None):
    """Per class the bool grid from the raw JSON: pyquaternion pose, devkit Box corners, covers per centre.

    ``box_classes``: box class -> predicate on a category name (default: vehicle, human and
    movable_object by the first part of the name); a box goes to every class whose predicate holds.

    Also returns ``_shapes`` (class -> grid-frame polygons) and ``_centres`` for assert_grid_equal.
    """
    t = tables or raw_tables(root, version)
    sensor_channel = {s["token"]: s["channel"] for s in t["sensor"]}
    calib_channel = {c["token"]: sensor_channel[c["sensor_token"]] for c in t["calibrated_sensor"]}
    lidar = next(sd for sd in t["sample_data"] if sd["sample_token"] == sample_token and sd["is_key_frame"]
                 and calib_channel[sd["calibrated_sensor_token"]] == "LIDAR_TOP")
    pose = next(p for p in t["ego_pose"] if p["token"] == lidar["ego_pose_token"])
    q = Quaternion(pose["rotation"])
    yaw = np.arctan2(q.rotation_matrix[1, 0], q.rotation_matrix[0, 0])
    ego_q, ego_t = Quaternion(axis=[0, 0, 1], angle=yaw), np.array(pose["translation"], dtype=float)

    x0, x1, dx = grid.xbound
    y0, y1, dy = grid.ybound
    xs = x0 + (np.arange(grid.H) + 0.5) * dx
    ys = y0 + (np.arange(grid.W) + 0.5) * dy
    points = shapely.points(*np.meshgrid(xs, ys, indexing="ij"))
    window = shapely.box(x0, y0, x1, y1)

    def cover(polys):
        out = np.zeros((grid.H, grid.W), dtype=bool)
        for p in polys:
            if p.intersects(window):  # a polygon away from the grid covers no centre
                out |= shapely.covers(p, points)
        return out

    data_classes = require("nuscenes.utils.data_classes")

    cat_name = {c["token"]: c["name"] for c in t["category"]}
    cat_of_instance = {i["token"]: cat_name[i["category_token"]] for i in t["instance"]}
    if box_classes is None:
        box_classes = {p: (lambda c, p=p: c.split(".")[0] == p) for p in ("vehicle", "human", "movable_object")}
    boxes = {name: [] for name in box_classes}
    for a in t["sample_annotation"]:
        if a["sample_token"] != sample_token or int(a["visibility_token"] or 0) < min_visibility:
            continue
        box = data_classes.Box(a["translation"], a["size"], Quaternion(a["rotation"]))
        box.translate(-ego_t)
        box.rotate(ego_q.inverse)
        category = cat_of_instance[a["instance_token"]]
        for name, belongs in box_classes.items():
            if belongs(category):
                boxes[name].append(shapely.Polygon(box.bottom_corners()[:2].T))
    out = {name: cover(polys) for name, polys in boxes.items()}
    shapes = dict(boxes)

    sample = next(x for x in t["sample"] if x["token"] == sample_token)
    scene = next(x for x in t["scene"] if x["token"] == sample["scene_token"])
    location = next(x for x in t["log"] if x["token"] == scene["log_token"])["location"]
    m = json.loads((Path(root) / "maps" / "expansion" / f"{location}.json").read_text())
    node = {n["token"]: (n["x"], n["y"]) for n in m["node"]}
    poly_rec = {p["token"]: p for p in m["polygon"]}
    rot = ego_q.inverse.rotation_matrix[:2, :2]

    def local(tokens):
        xy = np.array([node[k] for k in tokens]) - ego_t[:2]
        return xy @ rot.T

    for layer in layers:
        tokens = [tok for r in m[layer]
                  for tok in (r["polygon_tokens"] if layer == "drivable_area" else [r["polygon_token"]])]
        polys = []
        for tok in tokens:
            rec = poly_rec[tok]
            poly = shapely.Polygon(local(rec["exterior_node_tokens"]), [local(h["node_tokens"]) for h in rec["holes"]])
            polys.append(poly if poly.is_valid else shapely.make_valid(poly))
        out[layer] = cover(polys)
        shapes[layer] = polys
    out["_shapes"], out["_centres"] = shapes, (xs, ys)
    return out


def assert_grid_equal(got, expect, name, msg=""):
    """Equal on every cell, except where the centre lies within 1e-6 m of the expected boundary.

    Two float64 evaluations of one transform (ours, and pyquaternion/devkit Box here) differ by
    ~1e-13 m, which decides a centre lying exactly on an edge either way; the rasteriser itself is
    checked bit-exactly against covers on identical inputs in test_gt_raster.py.
    """
    diff = np.argwhere(got != expect[name])
    if len(diff) == 0:
        return
    xs, ys = expect["_centres"]
    pts = shapely.points(xs[diff[:, 0]], ys[diff[:, 1]])
    dist = np.min([shapely.distance(p.boundary, pts) for p in expect["_shapes"][name]], axis=0)
    far = diff[dist >= 1e-6]
    assert len(far) == 0, f"{msg} {name}: cells {far[:5].tolist()} differ away from any boundary"
    assert len(diff) <= 8, f"{msg} {name}: {len(diff)} boundary cells differ"
