"""The synthetic world: tables, map, consistency between LiDAR / cameras / annotations, conditions.

Checks use plain numpy written here (quaternions, transforms, projections) and shapely on the
written map JSON, never the generator's own transforms. The generator is only used to rebuild
a frame's per-pixel / per-point object ids, which the files cannot carry.
"""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from shapely.geometry import Point, Polygon

from laptnet_cli.errors import LaptnetError

TABLES = ("attribute", "calibrated_sensor", "category", "ego_pose", "instance", "log", "map", "sample",
          "sample_annotation", "sample_data", "scene", "sensor", "visibility")
CAMS = ("CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_BACK_RIGHT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_FRONT_LEFT")


# -- independent helpers ----------------------------------------------------------------------------
def rot(q):
    """Rotation of a wxyz quaternion by pyquaternion (what the devkit uses), not laptnet's code."""
    from pyquaternion import Quaternion

    return Quaternion(np.asarray(q, float)).normalised.rotation_matrix


def mat(t, q):
    m = np.eye(4)
    m[:3, :3] = rot(q)
    m[:3, 3] = t
    return m


class DB:
    def __init__(self, root: Path, version="v1.0-synth"):
        self.root = root
        self.t = {n: json.loads((root / version / f"{n}.json").read_text()) for n in TABLES}
        self.by = {n: {r["token"]: r for r in recs} for n, recs in self.t.items()}

    def get(self, table, tok):
        return self.by[table][tok]

    def sd_of(self, sample_tok, channel):
        for sd in self.t["sample_data"]:
            cs = self.get("calibrated_sensor", sd["calibrated_sensor_token"])
            sensor = self.get("sensor", cs["sensor_token"])
            if sd["sample_token"] == sample_tok and sd["is_key_frame"] and sensor["channel"] == channel:
                return sd
        raise KeyError(channel)

    def global_from_sensor(self, sd):
        ep = self.get("ego_pose", sd["ego_pose_token"])
        cs = self.get("calibrated_sensor", sd["calibrated_sensor_token"])
        return mat(ep["translation"], ep["rotation"]) @ mat(cs["translation"], cs["rotation"])

    def scene_samples(self, scene):
        out, tok = [], scene["first_sample_token"]
        while tok:
            out.append(self.get("sample", tok))
            tok = out[-1]["next"]
        return out

    def anns(self, sample_tok):
        return [a for a in self.t["sample_annotation"] if a["sample_token"] == sample_tok]


def inside_box(points, ann, inflate):
    """Which global points lie inside an annotation box ([w, length, h], yaw-only) grown by ``inflate``."""
    w, length, h = ann["size"]
    local = (points - np.asarray(ann["translation"])) @ rot(ann["rotation"])  # R^T p
    return ((np.abs(local[:, 0]) <= length / 2 + inflate) & (np.abs(local[:, 1]) <= w / 2 + inflate)
            & (np.abs(local[:, 2]) <= h / 2 + inflate))


@pytest.fixture(scope="module")
def db(synth_root):
    return DB(synth_root)


@pytest.fixture(scope="module")
def worlds(synth_params):
    from laptnet_cli.synth import make_config
    from laptnet_cli.synth.world import SceneWorld

    p = {k: v for k, v in synth_params.items() if k not in ("workers", "progress")}
    cfg = make_config(**p)
    return [SceneWorld(cfg, i) for i in range(cfg.scenes)]


def scene_named(db, name):
    return next(s for s in db.t["scene"] if s["name"] == name)


# -- tables and files -------------------------------------------------------------------------------
def test_tables_records_and_links(db, synth_root):
    t = db.t
    assert len(t["visibility"]) == 4 and {v["token"] for v in t["visibility"]} == {"1", "2", "3", "4"}
    assert len(t["attribute"]) == 8 and len(t["category"]) == 23
    assert all(isinstance(c["index"], int) for c in t["category"])
    assert sorted(s["channel"] for s in t["sensor"]) == sorted(CAMS + ("LIDAR_TOP",))
    hexre = re.compile(r"^[0-9a-f]{32}$")
    for name in TABLES:
        if name != "visibility":
            toks = [r["token"] for r in t[name]]
            assert all(hexre.match(x) for x in toks), name
            assert len(set(toks)) == len(toks), name
    logged = {tok for m in t["map"] for tok in m["log_tokens"]}
    assert {lg["token"] for lg in t["log"]} <= logged
    for m in t["map"]:
        assert (synth_root / m["filename"]).is_file()
    # every file referenced exists, with the right size for LiDAR (5 float32 per point)
    for sd in t["sample_data"]:
        path = synth_root / sd["filename"]
        assert path.is_file(), sd["filename"]
        if sd["fileformat"] == "pcd":
            assert path.stat().st_size % 20 == 0 and path.stat().st_size > 0
            assert sd["filename"].startswith("samples/" if sd["is_key_frame"] else "sweeps/")
    splits = json.loads((synth_root / "v1.0-synth" / "splits.json").read_text())
    assert set(splits) == {"train", "val"} and all(splits.values())
    assert sorted(splits["train"] + splits["val"]) == sorted(s["name"] for s in t["scene"])


def test_lidar_sweeps_chain_and_point_to_next_key_frame(db):
    for scene in db.t["scene"]:
        samples = db.scene_samples(scene)
        assert len(samples) == scene["nbr_samples"] and samples[-1]["token"] == scene["last_sample_token"]
        key = db.sd_of(samples[-1]["token"], "LIDAR_TOP")
        chain = [key]
        while chain[-1]["prev"]:
            chain.append(db.get("sample_data", chain[-1]["prev"]))
        chain = chain[::-1]
        ts = [c["timestamp"] for c in chain]
        assert all(b > a for a, b in zip(ts[:-1], ts[1:], strict=True))
        assert np.allclose(np.diff(ts), 50_000, atol=1_000)  # 20 Hz
        keys = [n for n, c in enumerate(chain) if c["is_key_frame"]]
        assert len(keys) == len(samples)
        assert all(b - a == 10 for a, b in zip(keys[:-1], keys[1:], strict=True))  # 9 sweeps between key frames
        sample_ts = {s["token"]: s["timestamp"] for s in samples}
        for c in chain:  # a sweep belongs to the next key frame at or after it
            assert sample_ts[c["sample_token"]] >= c["timestamp"]
            later = [t for t in sample_ts.values() if t >= c["timestamp"]]
            assert sample_ts[c["sample_token"]] == min(later)
        for n, c in enumerate(chain[:-1]):
            assert db.get("sample_data", c["next"])["token"] == chain[n + 1]["token"]


def test_cameras_have_own_times_and_poses(db):
    sample = db.t["sample"][1]
    lid = db.sd_of(sample["token"], "LIDAR_TOP")
    assert lid["timestamp"] == sample["timestamp"]
    lp = np.array(db.get("ego_pose", lid["ego_pose_token"])["translation"])
    for ch in CAMS:
        sd = db.sd_of(sample["token"], ch)
        dt = lid["timestamp"] - sd["timestamp"]
        assert 1_000 <= dt <= 60_000, ch  # a few ms before the LiDAR key frame
        cp = np.array(db.get("ego_pose", sd["ego_pose_token"])["translation"])
        assert 0 < np.linalg.norm(cp - lp) < 1.0
        assert (sd["width"], sd["height"]) == (400, 225)
        K = np.array(db.get("calibrated_sensor", sd["calibrated_sensor_token"])["camera_intrinsic"])
        assert K.shape == (3, 3) and 0.7 * 400 / 2 < K[0, 2] < 1.3 * 400 / 2
    cs = db.get("calibrated_sensor", lid["calibrated_sensor_token"])
    R = rot(cs["rotation"])
    assert np.allclose(R @ [1, 0, 0], [0, -1, 0], atol=0.05)  # lidar x = ego right
    assert np.allclose(R @ [0, 1, 0], [1, 0, 0], atol=0.05)  # lidar y = ego forward
    cam = db.get("calibrated_sensor", db.sd_of(sample["token"], "CAM_FRONT")["calibrated_sensor_token"])
    assert np.allclose(rot(cam["rotation"]) @ [0, 0, 1], [1, 0, 0], atol=0.05)  # optical axis forward


#: Nominal yaw (degrees, ego frame) of each camera's optical axis on the nuScenes rig.
NOMINAL_YAW = {"CAM_FRONT": 0.0, "CAM_FRONT_RIGHT": -55.0, "CAM_BACK_RIGHT": -110.0, "CAM_BACK": 180.0,
               "CAM_BACK_LEFT": 110.0, "CAM_FRONT_LEFT": 55.0}


def test_every_camera_is_upright_and_looks_along_its_nominal_yaw(db):
    channel = {s["token"]: s["channel"] for s in db.t["sensor"]}
    seen = set()
    for cs in db.t["calibrated_sensor"]:
        ch = channel[cs["sensor_token"]]
        if ch == "LIDAR_TOP":
            continue
        R = rot(cs["rotation"])
        assert np.allclose(R @ [0, 1, 0], [0, 0, -1], atol=0.02), ch  # image down = ego down
        axis = R @ [0, 0, 1]
        yaw = np.degrees(np.arctan2(axis[1], axis[0]))
        assert abs((yaw - NOMINAL_YAW[ch] + 180) % 360 - 180) < 1.5, (ch, yaw)
        assert abs(axis[2]) < 0.02, ch  # optical axis level
        right = R @ [1, 0, 0]  # image right = the right of the viewing direction
        assert np.allclose(right, [np.sin(np.radians(yaw)), -np.cos(np.radians(yaw)), 0], atol=0.02), ch
        seen.add(ch)
    assert seen == set(NOMINAL_YAW)


def test_day_front_image_has_sky_on_top_and_ground_below(db, synth_root, worlds):
    scene = scene_named(db, worlds[0].name)  # the day scene
    assert "night" not in scene["description"].lower()
    top, bottom = [], []
    for s in db.scene_samples(scene):
        img = cv2.imread(str(synth_root / db.sd_of(s["token"], "CAM_FRONT")["filename"]))[..., ::-1] / 255.0
        sky = (img[..., 2] > img[..., 0] + 0.15) & (img[..., 2] > 0.6)  # the blue sky gradient
        top.append(sky[:10].mean())
        bottom.append(sky[-20:].mean())
    assert np.mean(top) > 0.15 and max(bottom) < 0.01, (top, bottom)


def test_annotations_instances_and_categories(db):
    t = db.t
    cats = {c["token"]: c["name"] for c in t["category"]}
    used = {cats[i["category_token"]] for i in t["instance"]}
    assert sum(c.startswith("vehicle.") for c in used) >= 2
    assert any(c.startswith("human.pedestrian.") for c in used)
    assert any(c.startswith("movable_object.") for c in used)
    for inst in t["instance"]:
        chain, tok = [], inst["first_annotation_token"]
        while tok:
            chain.append(db.get("sample_annotation", tok))
            tok = chain[-1]["next"]
        assert len(chain) == inst["nbr_annotations"] and chain[-1]["token"] == inst["last_annotation_token"]
        assert all(a["instance_token"] == inst["token"] for a in chain)
    vis = [a["visibility_token"] for a in t["sample_annotation"]]
    assert set(vis) <= {"1", "2", "3", "4"} and {"1", "4"} <= set(vis)
    assert any(a["num_lidar_pts"] > 50 for a in t["sample_annotation"])
    # moving and parked tracks: some instances move more than 2 m over their track, many do not
    moved = []
    for inst in t["instance"]:
        a0 = db.get("sample_annotation", inst["first_annotation_token"])
        a1 = db.get("sample_annotation", inst["last_annotation_token"])
        moved.append(np.hypot(*(np.array(a1["translation"][:2]) - a0["translation"][:2])))
    moved = np.array(moved)
    assert (moved > 2).sum() >= 3 and (moved < 0.01).sum() >= 10


def test_map_expansion_schema_and_holes(db, synth_root):
    for log in db.t["log"]:
        path = synth_root / "maps" / "expansion" / f"{log['location']}.json"
        m = json.loads(path.read_text())
        assert len(m) == 19 and m["version"] == "1.3"
        assert isinstance(m["arcline_path_3"], dict) and isinstance(m["connectivity"], dict)
        nodes = {n["token"]: (n["x"], n["y"]) for n in m["node"]}
        polys = {p["token"]: p for p in m["polygon"]}

        def shape(ptok, polys=polys, nodes=nodes):
            p = polys[ptok]
            return Polygon([nodes[n] for n in p["exterior_node_tokens"]],
                           [[nodes[n] for n in h["node_tokens"]] for h in p["holes"]])

        drivable = [shape(pt) for rec in m["drivable_area"] for pt in rec["polygon_tokens"]]
        assert any(len(p.interiors) >= 1 for p in drivable) and all(p.is_valid for p in drivable)
        for layer in ("walkway", "ped_crossing", "carpark_area"):
            assert m[layer] and all(shape(r["polygon_token"]).area > 1.0 for r in m[layer]), layer
        # the ego of every scene in this location drives on the drivable area
        for scene in db.t["scene"]:
            if scene["log_token"] != log["token"]:
                continue
            for s in db.scene_samples(scene):
                ep = db.get("ego_pose", db.sd_of(s["token"], "LIDAR_TOP")["ego_pose_token"])
                assert any(p.covers(Point(ep["translation"][:2])) for p in drivable)


def map_layers(m) -> dict:
    """Every polygon layer of a map-expansion dict as shapely polygons (holes kept), parsed here."""
    nodes = {n["token"]: (n["x"], n["y"]) for n in m["node"]}
    polys = {p["token"]: p for p in m["polygon"]}

    def shape(ptok):
        p = polys[ptok]
        return Polygon([nodes[n] for n in p["exterior_node_tokens"]],
                       [[nodes[n] for n in h["node_tokens"]] for h in p["holes"]])

    out = {}
    for layer in ("drivable_area", "road_segment", "lane", "ped_crossing", "walkway", "carpark_area"):
        toks = [t for r in m[layer] for t in (r["polygon_tokens"] if "polygon_tokens" in r else [r["polygon_token"]])]
        out[layer] = [shape(t) for t in toks]
    return out


@pytest.fixture(scope="module")
def all_towns():
    """(town, its map expansion as the JSON text parses) for all four locations, seed 0."""
    from laptnet_cli.synth.layout import LOCATIONS, map_expansion
    from laptnet_cli.synth.world import token, town_for

    out = {}
    for loc in LOCATIONS:
        town = town_for(0, loc)
        out[loc] = (town, json.loads(json.dumps(map_expansion(town, lambda kind, key: token(0, f"map.{kind}", key)))))
    return out


def test_every_map_polygon_is_valid(all_towns, synth_root):
    # the devkit silently drops invalid non-drivable polygons while laptnet repairs them: the
    # synthetic maps must be valid so that both read the same map
    for loc, (_, m) in all_towns.items():
        path = synth_root / "maps" / "expansion" / f"{loc}.json"
        if path.exists():  # the written file is the dict this test checks
            assert json.loads(path.read_text()) == m, loc
        for layer, polys in map_layers(m).items():
            assert polys, (loc, layer)
            bad = [k for k, p in enumerate(polys) if not p.is_valid or p.area <= 0]
            assert not bad, (loc, layer, bad)


def test_zebra_stripes_lie_inside_the_crossing_polygons(all_towns):
    """Raster labels (camera colours, LiDAR intensity) agree with the map: every CROSSING pixel
    centre lies inside a ped_crossing polygon of the JSON, and each crossing is about half striped."""
    import shapely

    from laptnet_cli.synth.layout import CROSSING, RASTER_RES

    for loc, (town, m) in all_towns.items():
        crossings = map_layers(m)["ped_crossing"]
        rows, cols = np.nonzero(town.raster == CROSSING)
        x = town.raster_origin[0] + (cols + 0.5) * RASTER_RES
        y = town.raster_origin[1] + (rows + 0.5) * RASTER_RES
        # the bars end on the polygon's edge and cv2.fillPoly also fills the pixels its edge
        # lines pass through: a filled centre may lie up to about one pixel outside
        grown = shapely.unary_union([p.buffer(1.5 * RASTER_RES, join_style="mitre") for p in crossings])
        inside = shapely.contains_xy(grown, x, y)
        assert len(x) > 1000 and inside.all(), (loc, int((~inside).sum()), len(x))
        for p in crossings:
            x0, y0, x1, y1 = p.bounds
            c0, c1 = int((x0 - town.raster_origin[0]) / RASTER_RES), int((x1 - town.raster_origin[0]) / RASTER_RES) + 1
            r0, r1 = int((y0 - town.raster_origin[1]) / RASTER_RES), int((y1 - town.raster_origin[1]) / RASTER_RES) + 1
            rr, cc = np.mgrid[r0:r1, c0:c1]
            px = town.raster_origin[0] + (cc + 0.5) * RASTER_RES
            py = town.raster_origin[1] + (rr + 0.5) * RASTER_RES
            within = shapely.contains_xy(p, px, py)
            share = (town.raster[rr, cc][within] == CROSSING).mean()
            assert 0.35 < share < 0.65, (loc, share)  # 0.5 m bars, 0.5 m gaps


# -- world consistency -------------------------------------------------------------------------------
def test_lidar_box_hits_lie_inside_their_boxes(db, worlds, synth_root):
    from laptnet_cli.synth.writer import lidar_frame

    checked = 0
    for w in worlds[:2]:
        scene = scene_named(db, w.name)
        for k, s in enumerate(db.scene_samples(scene)[:2]):
            sd = db.sd_of(s["token"], "LIDAR_TOP")
            raw = np.fromfile(synth_root / sd["filename"], dtype="<f4").reshape(-1, 5)
            pts, ids = lidar_frame(w, int(w.key_lidar[k]))
            assert np.array_equal(pts, raw)  # the rebuilt frame is the written one
            g = raw[:, :3].astype(np.float64) @ db.global_from_sensor(sd)[:3, :3].T + db.global_from_sensor(sd)[:3, 3]
            anns = db.anns(s["token"])
            inside = np.zeros((len(anns), len(g)), bool)
            for n, a in enumerate(anns):
                inside[n] = inside_box(g, a, 0.12)
            hit_box = ids >= 0
            assert hit_box.sum() > 100
            assert inside[:, hit_box].any(axis=0).all()
            # points on buildings and poles lie outside every box (ground points touch box bottoms)
            assert (ids == -2).sum() > 100 and not inside[:, ids == -2].any()
            # num_lidar_pts: the box's hits are inside it, and so is (nearly) every point above the
            # ground inside it (a neighbour's points can fall in the grown margin)
            above = g[:, 2] > 0.06
            for n, a in enumerate(anns):
                assert 0.8 * (inside[n] & above).sum() - 2 <= a["num_lidar_pts"] <= inside[n].sum()
            checked += int(hit_box.sum())
    assert checked > 500


def project(db, sd, pts_global):
    """Global points -> (u, v, depth) in a camera, with the camera's own ego pose."""
    m = np.linalg.inv(db.global_from_sensor(sd))
    cam = pts_global @ m[:3, :3].T + m[:3, 3]
    K = np.array(db.get("calibrated_sensor", sd["calibrated_sensor_token"])["camera_intrinsic"])
    uvw = cam @ K.T
    return uvw[:, 0] / uvw[:, 2], uvw[:, 1] / uvw[:, 2], cam[:, 2]


def test_visible_box_centres_land_on_their_pixels(db, worlds):
    from laptnet_cli.synth.writer import camera_frame

    w = worlds[0]  # the day scene
    scene = scene_named(db, w.name)
    good = total = 0
    for k, s in enumerate(db.scene_samples(scene)[:2]):
        anns = [a for a in db.anns(s["token"]) if a["visibility_token"] == "4"]
        for ch in CAMS:
            sd = db.sd_of(s["token"], ch)
            _, ids, scale, _ = camera_frame(w, ch, k)
            assert scale == 1.0
            # the actor behind each annotation, matched by position at the camera's time
            centres, _, _ = w.boxes_at(sd["timestamp"])
            for a in anns:
                c = np.array(a["translation"])
                u, v, z = project(db, sd, c[None])
                if z[0] < 1 or not (0 <= u[0] < 400 and 0 <= v[0] < 225):
                    continue
                # the actor index of this annotation: the box nearest its centre (moving boxes
                # shift by centimetres between the LiDAR and camera times)
                actor = int(np.argmin(np.hypot(*(centres[:, :2] - c[:2]).T)))
                total += 1
                good += ids[int(v[0]), int(u[0])] == actor
    assert total >= 10
    assert good >= 0.9 * total


def test_drivable_ground_has_drivable_colour(db, worlds, synth_root):
    from laptnet_cli.synth.layout import DRIVABLE
    from laptnet_cli.synth.render import PALETTE
    from laptnet_cli.synth.writer import camera_frame

    w = worlds[0]
    scene = scene_named(db, w.name)
    m = json.loads((synth_root / "maps" / "expansion" / f"{w.location}.json").read_text())
    nodes = {n["token"]: (n["x"], n["y"]) for n in m["node"]}
    polys = {p["token"]: p for p in m["polygon"]}
    def shape(t):
        return Polygon([nodes[n] for n in polys[t]["exterior_node_tokens"]],
                       [[nodes[n] for n in h["node_tokens"]] for h in polys[t]["holes"]])

    drivable = [shape(t) for r in m["drivable_area"] for t in r["polygon_tokens"]]
    crossings = [shape(r["polygon_token"]) for r in m["ped_crossing"]]
    palette = {k: np.array(v) * 255 for k, v in PALETTE.items()}
    checked = 0
    for k, s in enumerate(db.scene_samples(scene)):
        sd = db.sd_of(s["token"], "CAM_FRONT")
        img = cv2.imread(str(synth_root / sd["filename"]))[..., ::-1].astype(float)
        _, ids, _, _ = camera_frame(w, "CAM_FRONT", k)
        g_from_e = db.global_from_sensor(sd) @ np.linalg.inv(mat(*(lambda c: (c["translation"], c["rotation"]))(
            db.get("calibrated_sensor", sd["calibrated_sensor_token"]))))
        for ahead in (6.0, 8.0, 10.0, 13.0):
            p = g_from_e @ [ahead, 0.0, -g_from_e[2, 3], 1.0]
            p[2] = 0.0  # on the ground
            pt = Point(p[:2])
            if not any(d.covers(pt) for d in drivable) or any(c.buffer(0.8).covers(pt) for c in crossings):
                continue
            u, v, z = project(db, sd, p[None, :3])
            r, c = int(v[0]), int(u[0])
            if z[0] < 1 or not (3 <= c < 397 and 3 <= r < 222) or ids[r, c] != -1:
                continue  # outside the image or hidden behind an object
            patch = img[r - 2:r + 3, c - 2:c + 3].reshape(-1, 3).mean(axis=0)
            nearest = min(palette, key=lambda key: np.linalg.norm(palette[key] - patch))
            assert nearest == DRIVABLE, (patch, palette[DRIVABLE])
            checked += 1
    assert checked >= 2


# -- conditions ------------------------------------------------------------------------------------
def test_descriptions_conditions_night_darker_rain_fewer_points(db, worlds, synth_root):
    from laptnet_cli.synth.lidar import scan
    from laptnet_cli.synth.world import rng_for

    desc = {w.name: scene_named(db, w.name)["description"] for w in worlds}
    day, night, rain = (scene_named(db, w.name) for w in worlds)
    assert "night" not in day["description"].lower() and "rain" not in day["description"].lower()
    assert night["description"].startswith("Night") and rain["description"].startswith("Rain"), desc

    def mean_intensity(scene):
        vals = []
        for s in db.scene_samples(scene):
            for ch in CAMS:
                vals.append(cv2.imread(str(synth_root / db.sd_of(s["token"], ch)["filename"])).mean())
        return float(np.mean(vals))

    assert mean_intensity(night) < 0.45 * mean_intensity(day)
    # rain: the same world and pose scanned wet and dry
    w = worlds[2]
    us = int(w.lidar_us[w.key_lidar[1]])
    wet, _ = scan(w, us, rng_for(0, 99))
    w.rain = False
    try:
        dry, _ = scan(w, us, rng_for(0, 99))
    finally:
        w.rain = True
    assert len(wet) < 0.92 * len(dry)  # ~15 % of returns lost (more at long range), droplets added
    # rain images are blurrier: less high-frequency energy than dry day images of the same size
    def lap(scene):
        images = [cv2.imread(str(synth_root / db.sd_of(s["token"], "CAM_FRONT")["filename"]), 0)
                  for s in db.scene_samples(scene)]
        return np.mean([cv2.Laplacian(image, cv2.CV_64F).var() for image in images])

    assert lap(rain) < lap(day)


# -- small parts against hand-worked cases ------------------------------------------------------------
def test_closed_ring_heading_is_continuous_at_the_seam():
    from laptnet_cli.synth.actors import Path as Track

    square = Track(np.array([[0.0, 0], [4, 0], [4, 4], [0, 4], [0, 0]]), closed=True)  # CCW, 16 m
    def wrap(a):
        return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi

    _, yaw = square.at(np.array([0.0, 16.0, 2.0, 15.999]))
    assert np.allclose(wrap(yaw[:2]), -np.pi / 4)  # the corner at the seam: between -90 and 0 degrees
    assert np.isclose(wrap(yaw[2]), 0.0)  # mid first side
    assert abs(wrap(yaw[3] - yaw[0])) < 1e-3  # no jump just before the seam
    _, mid_corner = square.at(4.0)
    assert np.isclose(wrap(mid_corner), np.pi / 4)  # the other corners were already averaged


def test_prims_at_places_every_part_on_its_actor(worlds):
    w = worlds[0]
    us = int(w.sample_us[1])
    prims = w.prims_at(us)
    centres, yaws, _ = w.boxes_at(us)
    n_static = len(w.town.buildings) + len(w.town.poles)
    assert (prims.obj[:n_static] == -2).all() and np.allclose(prims.centre[:n_static, :2], np.concatenate(
        [w.town.buildings[:, :2], w.town.poles]))
    row = n_static
    for k, a in enumerate(w.actors):  # one actor at a time, the obvious way
        c, s = np.cos(yaws[k]), np.sin(yaws[k])
        for part in a.parts:
            want = [centres[k, 0] + c * part[0] - s * part[1], centres[k, 1] + s * part[0] + c * part[1], part[2]]
            assert np.allclose(prims.centre[row], want) and prims.yaw[row] == yaws[k] and prims.obj[row] == k
            assert np.array_equal(prims.half[row], part[3:6]) and np.array_equal(prims.colour[row], part[6:9])
            row += 1
    assert row == len(prims) and len(w.actors) > 10


def test_ground_hit_keeps_the_ray_dtype():
    from laptnet_cli.synth.raycast import ground_hit

    origin = np.array([1000.0, 2000.0, 1.8413])
    dirs = np.array([[[0.6, 0.0, -0.8], [0.0, 0.0, 1.0]], [[0.8, 0.0, -0.6], [0.1, 0.1, -1e-3]]])
    t = ground_hit(origin, dirs, 80.0)
    assert t.dtype == np.float64
    assert t[0, 0] == 1.8413 / 0.8 and t[1, 0] == 1.8413 / 0.6  # exact in float64
    assert np.isinf(t[0, 1]) and np.isinf(t[1, 1])  # upwards; beyond t_max
    assert ground_hit(origin, dirs.astype(np.float32), 80.0).dtype == np.float32


def test_long_scenes_in_one_location_do_not_overlap_in_time():
    from laptnet_cli.synth import make_config
    from laptnet_cli.synth.world import SceneWorld

    cfg = make_config(scenes=2, samples_per_scene=200, image_size=(64, 36), locations=["boston-seaport"])
    a, b = SceneWorld(cfg, 0), SceneWorld(cfg, 1)
    assert a.lidar_us[-1] - a.lidar_us[0] > 90_000_000  # longer than the old fixed 90 s spacing
    assert b.lidar_us[0] > a.lidar_us[-1] + 1_000_000


# -- determinism, CLI, atomic output ---------------------------------------------------------------------
def _tiny(root, seed):
    from laptnet_cli.synth import generate_dataset

    return generate_dataset(root, seed=seed, scenes=1, samples_per_scene=2, image_size=(160, 90), workers=1,
                            progress=False, locations=["boston-seaport"])


def test_deterministic_for_a_seed(tmp_path):
    """Run b in a fresh process (no cached towns) with two workers: the same bytes as run a."""
    _tiny(tmp_path / "a", 5)
    code = ("from laptnet_cli.synth import generate_dataset; import sys; "
            "generate_dataset(sys.argv[1], seed=5, scenes=1, samples_per_scene=2, image_size=(160, 90), workers=2, "
            "progress=False, locations=['boston-seaport'])")
    subprocess.run([sys.executable, "-c", code, str(tmp_path / "b")], check=True, timeout=300)
    _tiny(tmp_path / "c", 6)
    files = sorted(p.relative_to(tmp_path / "a") for p in (tmp_path / "a").rglob("*") if p.is_file())
    assert len(files) > 20
    for rel in files:
        assert (tmp_path / "a" / rel).read_bytes() == (tmp_path / "b" / rel).read_bytes(), rel
    ann = "v1.0-synth/sample_annotation.json"
    assert (tmp_path / "a" / ann).read_bytes() != (tmp_path / "c" / ann).read_bytes()
    jpg_a = sorted((tmp_path / "a" / "samples" / "CAM_FRONT").iterdir())[0].read_bytes()
    jpg_c = sorted((tmp_path / "c" / "samples" / "CAM_FRONT").iterdir())[0].read_bytes()
    assert jpg_a != jpg_c


def test_ray_grids_are_bounded_and_dropped_after_a_run(worlds, monkeypatch, tmp_path):
    from laptnet_cli.synth import render, writer

    monkeypatch.setattr(render, "_RAYS_MAX", 2)
    render.clear_ray_cache()
    w = worlds[0]
    for ch in CAMS[:3]:
        rays = render._camera_rays(w, ch, 1.0)
        assert rays.shape == (225, 400, 3) and rays.dtype == np.float32
    assert len(render._RAYS) == 2  # the first camera's grid was dropped
    assert "_ray_cache" not in w.__dict__
    # a worker keeps one self-built world at a time
    writer._init(w.config, str(tmp_path))
    first = writer._world(1)
    assert writer._world(1) is first
    writer._world(2)
    assert list(writer._STATE["built"]) == [2]
    writer._reset()
    _tiny(tmp_path / "ds", 2)  # a one-worker run leaves no worlds or ray grids behind
    assert not writer._STATE["worlds"] and not writer._STATE["built"] and not render._RAYS


def test_refuses_non_empty_folder_and_bad_options(tmp_path, capsys):
    from laptnet_cli.cli import main

    out = tmp_path / "ds"
    out.mkdir()
    (out / "keep.txt").write_text("x")
    with pytest.raises(SystemExit) as exc:
        main(["synth", "--out", str(out), "--scenes", "1", "--samples-per-scene", "1"])
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: --out") and "1 file that no laptnet command wrote" in err and "\n" not in err
    assert (out / "keep.txt").read_text() == "x"
    for args, word in ((["--image-size", "12"], "--image-size"), (["--location", "paris"], "--location"),
                       (["--condition", "fog"], "--condition"), (["--scenes", "0"], "--scenes")):
        with pytest.raises(SystemExit) as exc:
            main(["synth", "--out", str(tmp_path / "new"), *args])
        assert exc.value.code == 2
        assert capsys.readouterr().err.startswith(f"error: {word}")
        assert not (tmp_path / "new").exists()


def test_interrupted_run_leaves_nothing(tmp_path, monkeypatch):
    from laptnet_cli.synth import writer

    def boom(*a, **k):
        raise LaptnetError("simulated failure while writing tables")

    monkeypatch.setattr(writer, "_tables", boom)
    with pytest.raises(LaptnetError):
        _tiny(tmp_path / "ds", 1)
    assert list(tmp_path.iterdir()) == []
