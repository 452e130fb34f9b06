"""A tiny hand-made nuScenes-format dataset for reader tests (independent of the synthetic world).

Two scenes in one log, two samples each, LIDAR_TOP with one sweep between key frames and CAM_FRONT
key frames; three boxes. Every number is chosen by hand so that tests can state expectations.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

VERSION = "v1.0-handmade"


def _write(path: Path, obj) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(obj))


def make_dataset(root: Path, version: str = VERSION, splits: dict | None = None) -> Path:
    """Write the dataset under ``root`` and return it."""
    root = Path(root)
    vdir = root / version
    q_id = [1.0, 0.0, 0.0, 0.0]
    q_yaw90 = [float(np.cos(np.pi / 4)), 0.0, 0.0, float(np.sin(np.pi / 4))]
    sensors = [
        {"token": "s_lidar", "channel": "LIDAR_TOP", "modality": "lidar"},
        {"token": "s_cam", "channel": "CAM_FRONT", "modality": "camera"},
    ]
    calibs = [
        {"token": "c_lidar", "sensor_token": "s_lidar", "translation": [1.0, 0.0, 2.0], "rotation": q_id,
         "camera_intrinsic": []},
        {"token": "c_cam", "sensor_token": "s_cam", "translation": [1.5, 0.0, 1.5],
         "rotation": [0.5, -0.5, 0.5, -0.5], "camera_intrinsic": [[800.0, 0, 400.0], [0, 800.0, 225.0], [0, 0, 1]]},
    ]
    scenes, samples, sds, poses, anns = [], [], [], [], []
    # scene-0002 listed first in the table to check ordering by name
    for s_idx, (scene_name, x0, yaw_q) in enumerate([("scene-0002", 100.0, q_yaw90), ("scene-0001", 500.0, q_id)]):
        sample_tokens = [f"{scene_name}_k0", f"{scene_name}_k1"]
        scenes.append({"token": f"sc_{scene_name}", "name": scene_name, "log_token": "log0",
                       "description": "Night, rain, parking lot" if s_idx == 0 else "Day, intersection",
                       "nbr_samples": 2, "first_sample_token": sample_tokens[0], "last_sample_token": sample_tokens[1]})
        lidar_tokens = [f"{scene_name}_lk0", f"{scene_name}_lsweep", f"{scene_name}_lk1"]
        for k, tok in enumerate(sample_tokens):
            samples.append({"token": tok, "timestamp": 1_000_000 * (k + 1) + s_idx * 10_000_000,
                            "scene_token": f"sc_{scene_name}",
                            "prev": sample_tokens[k - 1] if k else "", "next": sample_tokens[k + 1] if k == 0 else ""})
        for j, tok in enumerate(lidar_tokens):
            ts = 1_000_000 + 500_000 * j + s_idx * 10_000_000
            key = j != 1
            sds.append({"token": tok, "sample_token": sample_tokens[0] if j == 0 else sample_tokens[1],
                        "ego_pose_token": f"ep_{tok}", "calibrated_sensor_token": "c_lidar", "timestamp": ts,
                        "fileformat": "pcd", "is_key_frame": key, "height": 0, "width": 0,
                        "filename": f"{'samples' if key else 'sweeps'}/LIDAR_TOP/{tok}.pcd.bin",
                        "prev": lidar_tokens[j - 1] if j else "", "next": lidar_tokens[j + 1] if j < 2 else ""})
            poses.append({"token": f"ep_{tok}", "timestamp": ts, "translation": [x0 + j, 200.0, 0.0],
                          "rotation": yaw_q})
        for k, tok in enumerate(sample_tokens):
            ctok = f"{tok}_cam"
            sds.append({"token": ctok, "sample_token": tok, "ego_pose_token": f"ep_{ctok}",
                        "calibrated_sensor_token": "c_cam",
                        "timestamp": 1_000_000 * (k + 1) + s_idx * 10_000_000 + 10_000, "fileformat": "jpg",
                        "is_key_frame": True, "height": 450, "width": 800, "filename": f"samples/CAM_FRONT/{ctok}.jpg",
                        "prev": "", "next": ""})
            poses.append({"token": f"ep_{ctok}", "timestamp": 0, "translation": [x0 + 2 * k + 0.1, 200.0, 0.0],
                          "rotation": yaw_q})
        # a camera sweep (non-key frame): must be dropped by the reader
        sds.append({"token": f"{scene_name}_camsweep", "sample_token": sample_tokens[1],
                    "ego_pose_token": f"ep_{scene_name}_camsweep",
                    "calibrated_sensor_token": "c_cam", "timestamp": 0, "fileformat": "jpg", "is_key_frame": False,
                    "height": 450, "width": 800, "filename": "sweeps/CAM_FRONT/x.jpg", "prev": "", "next": ""})
        poses.append({"token": f"ep_{scene_name}_camsweep", "timestamp": 0, "translation": [0, 0, 0], "rotation": q_id})
    anns = [
        {"token": "a_car", "sample_token": "scene-0001_k0", "instance_token": "i_car", "visibility_token": "4",
         "translation": [510.0, 200.0, 1.0], "size": [2.0, 4.0, 1.5], "rotation": q_id, "attribute_tokens": [],
         "num_lidar_pts": 10, "num_radar_pts": 0, "prev": "", "next": ""},
        {"token": "a_ped", "sample_token": "scene-0001_k0", "instance_token": "i_ped", "visibility_token": "",
         "translation": [505.0, 203.0, 0.9], "size": [0.6, 0.7, 1.8], "rotation": q_yaw90, "attribute_tokens": [],
         "num_lidar_pts": 3, "num_radar_pts": 0, "prev": "", "next": ""},
        {"token": "a_cone", "sample_token": "scene-0002_k1", "instance_token": "i_cone", "visibility_token": "2",
         "translation": [103.0, 205.0, 0.4], "size": [0.4, 0.4, 0.8], "rotation": q_id, "attribute_tokens": [],
         "num_lidar_pts": 1, "num_radar_pts": 0, "prev": "", "next": ""},
    ]
    categories = [{"token": "cat_car", "name": "vehicle.car", "description": "", "index": 17},
                  {"token": "cat_ped", "name": "human.pedestrian.adult", "description": "", "index": 2},
                  {"token": "cat_cone", "name": "movable_object.trafficcone", "description": "", "index": 12}]
    instances = [{"token": "i_car", "category_token": "cat_car", "nbr_annotations": 1,
                  "first_annotation_token": "a_car", "last_annotation_token": "a_car"},
                 {"token": "i_ped", "category_token": "cat_ped", "nbr_annotations": 1,
                  "first_annotation_token": "a_ped", "last_annotation_token": "a_ped"},
                 {"token": "i_cone", "category_token": "cat_cone", "nbr_annotations": 1,
                  "first_annotation_token": "a_cone", "last_annotation_token": "a_cone"}]
    tables = {
        "sensor": sensors, "calibrated_sensor": calibs, "scene": scenes, "sample": samples, "sample_data": sds,
        "ego_pose": poses, "sample_annotation": anns, "category": categories, "instance": instances,
        "attribute": [], "visibility": [{"token": str(i), "level": lvl, "description": ""} for i, lvl in
                                        enumerate(["v0-40", "v40-60", "v60-80", "v80-100"], start=1)],
        "log": [{"token": "log0", "logfile": "n015-handmade", "vehicle": "n015", "date_captured": "2026-01-01",
                 "location": "singapore-onenorth"}],
        "map": [{"token": "m0", "category": "semantic_prior", "filename": "", "log_tokens": ["log0"]}],
    }
    for name, records in tables.items():
        _write(vdir / f"{name}.json", records)
    if splits is not None:
        _write(vdir / "splits.json", splits)
    return root


def set_ego_pose(root: Path, pose_token: str, translation, rotation, version: str = VERSION) -> None:
    """Replace the translation and rotation (wxyz) of one ego_pose record of a written dataset."""
    path = Path(root) / version / "ego_pose.json"
    poses = json.loads(path.read_text())
    (pose,) = [p for p in poses if p["token"] == pose_token]
    pose["translation"] = [float(v) for v in translation]
    pose["rotation"] = [float(v) for v in rotation]
    path.write_text(json.dumps(poses))


def add_boxes(root: Path, sample_token: str, boxes, version: str = VERSION) -> list[str]:
    """Add annotations to one sample of a written dataset: ``boxes`` of (category name, translation,
    size [w, l, h], rotation wxyz), each its own instance (categories created as needed). Returns
    the new annotation tokens."""
    vdir = Path(root) / version
    tables = {n: json.loads((vdir / f"{n}.json").read_text()) for n in ("sample_annotation", "instance", "category")}
    category = {c["name"]: c["token"] for c in tables["category"]}
    tokens = []
    for name, translation, size, rotation in boxes:
        if name not in category:
            category[name] = f"cat_{len(category)}"
            tables["category"].append({"token": category[name], "name": name, "description": "", "index": 0})
        k = len(tables["sample_annotation"])
        ann, inst = f"a_extra{k}", f"i_extra{k}"
        tables["instance"].append({"token": inst, "category_token": category[name], "nbr_annotations": 1,
                                   "first_annotation_token": ann, "last_annotation_token": ann})
        tables["sample_annotation"].append({
            "token": ann, "sample_token": sample_token, "instance_token": inst, "visibility_token": "4",
            "translation": [float(v) for v in translation], "size": [float(v) for v in size],
            "rotation": [float(v) for v in rotation], "attribute_tokens": [], "num_lidar_pts": 1,
            "num_radar_pts": 0, "prev": "", "next": ""})
        tokens.append(ann)
    for name, records in tables.items():
        _write(vdir / f"{name}.json", records)
    return tokens


#: The 19 top-level keys of a map-expansion file (all required by the devkit's NuScenesMap).
MAP_KEYS = ("version", "canvas_edge", "node", "line", "polygon", "drivable_area", "road_segment", "road_block",
            "lane", "ped_crossing", "walkway", "stop_line", "carpark_area", "road_divider", "lane_divider",
            "traffic_light", "arcline_path_3", "connectivity", "lane_connector")


def write_map(root: Path, layers: dict, location: str = "singapore-onenorth") -> Path:
    """Write ``maps/expansion/<location>.json`` (loadable by the devkit) from shapely polygons:
    ``layers[name]`` is a list of polygons, or for drivable_area a list of records (lists of polygons),
    or for the line layers (road_divider, lane_divider) a list of LineStrings."""
    data = {k: [] for k in MAP_KEYS}
    data.update({"version": "1.3", "canvas_edge": [2000.0, 2000.0], "arcline_path_3": {}, "connectivity": {}})

    def ring(coords):
        tokens = []
        for x, y in list(coords)[:-1]:
            tokens.append(f"n{len(data['node'])}")
            data["node"].append({"token": tokens[-1], "x": float(x), "y": float(y)})
        return tokens

    def polygon(poly):
        data["polygon"].append({"token": f"p{len(data['polygon'])}", "exterior_node_tokens": ring(poly.exterior.coords),
                                "holes": [{"node_tokens": ring(h.coords)} for h in poly.interiors]})
        return data["polygon"][-1]["token"]

    for name, items in layers.items():
        for k, item in enumerate(items):
            if name in ("road_divider", "lane_divider"):  # line layers: LineStrings (or (N, 2) arrays)
                tokens = []
                for x, y in np.asarray(getattr(item, "coords", item), dtype=float).reshape(-1, 2):
                    tokens.append(f"n{len(data['node'])}")
                    data["node"].append({"token": tokens[-1], "x": float(x), "y": float(y)})
                data["line"].append({"token": f"l{len(data['line'])}", "node_tokens": tokens})
                extra = {"road_segment_token": ""} if name == "road_divider" else {"lane_divider_segments": []}
                data[name].append({"token": f"{name}{k}", "line_token": data["line"][-1]["token"], **extra})
            elif name == "drivable_area":
                data[name].append({"token": f"{name}{k}", "polygon_tokens": [polygon(p) for p in item]})
            else:
                data[name].append({"token": f"{name}{k}", "polygon_token": polygon(item)})
    path = Path(root) / "maps" / "expansion" / f"{location}.json"
    _write(path, data)
    return path
