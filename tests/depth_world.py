"""A hand-made moving-ego world for precompute-depth tests, and its independent reference maps.

The world (``make_world``) is built so that every number is known: the ego drives and turns
with small pitch and roll, each camera fires at its own time (so its ego pose differs from the
LiDAR's), LIDAR_TOP has a sweep between key frames, and the static scene is a ground plane, a
cylindrical wall and one square plate placed exactly 10 m in front of CAM_FRONT (at that camera's
own time in sample ``scene-0001_k1``). Expected values come from an independent implementation
of the devkit steps (nuscenes-format.md §3.2) with pyquaternion, and from the devkit itself.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

VERSION = "v1.0-depthworld"
CAMS = ("CAM_FRONT_LEFT", "CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_BACK_LEFT", "CAM_BACK", "CAM_BACK_RIGHT")
CAM_YAW_DEG = {"CAM_FRONT_LEFT": 55, "CAM_FRONT": 0, "CAM_FRONT_RIGHT": -55, "CAM_BACK_LEFT": 110, "CAM_BACK": 180,
               "CAM_BACK_RIGHT": -110}
CAM_DT_US = {"CAM_FRONT_LEFT": -25_000, "CAM_FRONT": 30_000, "CAM_FRONT_RIGHT": 5_000, "CAM_BACK_LEFT": 20_000,
             "CAM_BACK": 35_000, "CAM_BACK_RIGHT": 45_000}
PLATE_SAMPLE, PLATE_DEPTH = "scene-0001_k1", 10.0


def _rot_zyx(yaw, pitch, roll):
    cz, sz, cy, sy = math.cos(yaw), math.sin(yaw), math.cos(pitch), math.sin(pitch)
    cx, sx = math.cos(roll), math.sin(roll)
    rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    return rz @ ry @ rx


def _quat(rot):
    from pyquaternion import Quaternion

    return list(Quaternion(matrix=rot, atol=1e-9).normalised.elements)


def _ego(t_s, x0):
    """Ego pose at time t (s): 8 m/s, turning at 0.3 rad/s, with small pitch and roll."""
    yaw = 0.4 + 0.3 * t_s
    pos = np.array([x0 + 8.0 * t_s * math.cos(0.4 + 0.15 * t_s), 600.0 + 8.0 * t_s * math.sin(0.4 + 0.15 * t_s), 0.0])
    return pos, _rot_zyx(yaw, 0.02 * math.sin(3 * t_s), 0.015 * math.cos(2 * t_s))


LIDAR_T, LIDAR_R = np.array([0.94, 0.0, 1.84]), _rot_zyx(-math.pi / 2, 0.003, -0.002)
CAM_BASE = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])  # cam x->ego -y, y->-z, z->+x


def _cam_calib(name):
    yaw = math.radians(CAM_YAW_DEG[name])
    rot = _rot_zyx(yaw, 0.0, 0.0) @ CAM_BASE
    t = np.array([1.2 * math.cos(yaw) + 0.5, 0.6 * math.sin(yaw), 1.55])
    f = 809.2 if name == "CAM_BACK" else 1266.4
    return rot, t, [[f, 0.0, 816.3], [0.0, f, 491.5], [0.0, 0.0, 1.0]]


def _plate_points(rng, root_poses):
    """A 2 m x 2 m plate facing CAM_FRONT, exactly PLATE_DEPTH in front of it at its own time."""
    ego_t, ego_r = root_poses
    rot, t, _ = _cam_calib("CAM_FRONT")
    cam_r, cam_t = ego_r @ rot, ego_r @ t + ego_t  # camera -> global at the camera's time
    a, b = rng.uniform(-1, 1, (2, 1500))
    local = np.column_stack([a, b, np.full(a.size, PLATE_DEPTH)])
    return local @ cam_r.T + cam_t


def make_world(root: Path, n_ground=6000, n_wall=6000, seed=0, images=False) -> Path:
    """Write the dataset (two scenes of three samples, one LiDAR sweep between key frames)."""
    rng = np.random.default_rng(seed)
    root = Path(root)
    vdir = root / VERSION
    vdir.mkdir(parents=True, exist_ok=True)
    sensors = [{"token": "s_LIDAR_TOP", "channel": "LIDAR_TOP", "modality": "lidar"}]
    calibs = [{"token": "c_LIDAR_TOP", "sensor_token": "s_LIDAR_TOP", "translation": LIDAR_T.tolist(),
               "rotation": _quat(LIDAR_R), "camera_intrinsic": []}]
    for name in CAMS:
        rot, t, K = _cam_calib(name)
        sensors.append({"token": f"s_{name}", "channel": name, "modality": "camera"})
        calibs.append({"token": f"c_{name}", "sensor_token": f"s_{name}", "translation": t.tolist(),
                       "rotation": _quat(rot), "camera_intrinsic": K})
    scenes, samples, sds, poses = [], [], [], []
    for s_idx, (scene, x0) in enumerate([("scene-0001", 300.0), ("scene-0002", 900.0)]):
        centre = np.array([x0 + 6.0, 603.0])
        plate = None
        keys = [f"{scene}_k{k}" for k in range(3)]
        t_base = 1_600_000_000_000_000 + s_idx * 100_000_000
        scenes.append({"token": f"sc_{scene}", "name": scene, "description": "Day, hand-made", "log_token": "log0",
                       "nbr_samples": 3, "first_sample_token": keys[0], "last_sample_token": keys[-1]})
        for k, tok in enumerate(keys):
            samples.append({"token": tok, "timestamp": t_base + 500_000 * k, "scene_token": f"sc_{scene}",
                            "prev": keys[k - 1] if k else "", "next": keys[k + 1] if k < 2 else ""})
            if tok == PLATE_SAMPLE:
                plate = _ego((500_000 * k + CAM_DT_US["CAM_FRONT"]) * 1e-6, x0)
        lidar = []  # (token, sample_token, is_key, time offset us)
        for k in range(3):
            if k:
                lidar.append((f"{scene}_sweep{k}", keys[k], False, 500_000 * k - 250_000))
            lidar.append((f"{scene}_lidar{k}", keys[k], True, 500_000 * k))
        plate_pts = _plate_points(np.random.default_rng(seed + 7), plate) if plate is not None else np.zeros((0, 3))
        for j, (tok, s_tok, key, dt) in enumerate(lidar):
            e_t, e_r = _ego(dt * 1e-6, x0)
            folder = "samples" if key else "sweeps"
            sds.append({"token": tok, "sample_token": s_tok, "ego_pose_token": f"ep_{tok}",
                        "calibrated_sensor_token": "c_LIDAR_TOP",
                        "timestamp": t_base + dt, "fileformat": "pcd", "is_key_frame": key, "height": 0, "width": 0,
                        "filename": f"{folder}/LIDAR_TOP/{tok}.pcd.bin",
                        "prev": lidar[j - 1][0] if j else "", "next": lidar[j + 1][0] if j + 1 < len(lidar) else ""})
            poses.append({"token": f"ep_{tok}", "timestamp": t_base + dt, "translation": e_t.tolist(),
                          "rotation": _quat(e_r)})
            # The static world, sampled afresh for every sweep (as a spinning LiDAR would).
            r = 40 * np.sqrt(rng.uniform(0, 1, n_ground))
            phi = rng.uniform(0, 2 * np.pi, n_ground)
            ground = np.column_stack([e_t[0] + r * np.cos(phi), e_t[1] + r * np.sin(phi), np.zeros(n_ground)])
            phi = rng.uniform(0, 2 * np.pi, n_wall)
            wall = np.column_stack([centre[0] + 30 * np.cos(phi), centre[1] + 30 * np.sin(phi),
                                    rng.uniform(0, 5, n_wall)])
            world = np.concatenate([ground, wall, plate_pts])
            lidar_r, lidar_t = e_r @ LIDAR_R, e_r @ LIDAR_T + e_t  # lidar -> global
            local = (world - lidar_t) @ lidar_r  # R^T (p - t) row-wise
            cloud = np.column_stack([local, rng.uniform(0, 100, len(local)), rng.integers(0, 32, len(local))])
            path = root / folder / "LIDAR_TOP" / f"{tok}.pcd.bin"
            path.parent.mkdir(parents=True, exist_ok=True)
            cloud.astype("<f4").tofile(path)
        for k, tok in enumerate(keys):
            for name in CAMS:
                dt = 500_000 * k + CAM_DT_US[name]
                e_t, e_r = _ego(dt * 1e-6, x0)
                ctok = f"{tok}_{name}"
                sds.append({"token": ctok, "sample_token": tok, "ego_pose_token": f"ep_{ctok}",
                            "calibrated_sensor_token": f"c_{name}",
                            "timestamp": t_base + dt, "fileformat": "jpg", "is_key_frame": True, "height": 900,
                            "width": 1600,
                            "filename": f"samples/{name}/{ctok}.jpg", "prev": "", "next": ""})
                poses.append({"token": f"ep_{ctok}", "timestamp": t_base + dt, "translation": e_t.tolist(),
                              "rotation": _quat(e_r)})
                if images:
                    import cv2

                    (root / "samples" / name).mkdir(parents=True, exist_ok=True)
                    cv2.imwrite(str(root / "samples" / name / f"{ctok}.jpg"), np.zeros((900, 1600, 3), np.uint8))
    tables = {
        "sensor": sensors, "calibrated_sensor": calibs, "scene": scenes, "sample": samples, "sample_data": sds,
        "ego_pose": poses, "sample_annotation": [], "category": [], "instance": [], "attribute": [],
        "visibility": [{"token": str(i), "level": lvl, "description": ""} for i, lvl in
                       enumerate(["v0-40", "v40-60", "v60-80", "v80-100"], start=1)],
        "log": [{"token": "log0", "logfile": "n015-depthworld", "vehicle": "n015", "date_captured": "2026-01-01",
                 "location": "singapore-onenorth"}],
        "map": [{"token": "m0", "category": "semantic_prior", "filename": "", "log_tokens": ["log0"]}],
        "splits": {"train": ["scene-0001"], "val": ["scene-0002"]},
    }
    for name, records in tables.items():
        (vdir / f"{name}.json").write_text(json.dumps(records))
    return root


# --- the independent reference: the devkit's steps, pyquaternion, a Python loop for pooling ------
def raw_tables(root):
    vdir = Path(root) / VERSION
    return {name: {r["token"]: r for r in json.loads((vdir / f"{name}.json").read_text())}
            for name in ("sample_data", "ego_pose", "calibrated_sensor", "sample")}


def devkit_chain_points(root, lidar_sd_token, cam_sd_token):
    """Points of one LiDAR file in one camera frame, following map_pointcloud_to_image steps 1-4."""
    from pyquaternion import Quaternion

    t = raw_tables(root)
    lidar_sd, cam_sd = t["sample_data"][lidar_sd_token], t["sample_data"][cam_sd_token]
    pts = np.fromfile(Path(root) / lidar_sd["filename"], dtype="<f4").reshape(-1, 5)[:, :3].T.astype(np.float64)
    cs = t["calibrated_sensor"][lidar_sd["calibrated_sensor_token"]]
    pts = Quaternion(cs["rotation"]).rotation_matrix @ pts + np.array(cs["translation"])[:, None]  # 1: lidar -> ego
    ep = t["ego_pose"][lidar_sd["ego_pose_token"]]
    pts = Quaternion(ep["rotation"]).rotation_matrix @ pts + np.array(ep["translation"])[:, None]  # 2: ego -> global
    ep = t["ego_pose"][cam_sd["ego_pose_token"]]
    pts = Quaternion(ep["rotation"]).rotation_matrix.T @ (pts - np.array(ep["translation"])[:, None])  # 3: -> ego(cam)
    cs = t["calibrated_sensor"][cam_sd["calibrated_sensor_token"]]
    pts = Quaternion(cs["rotation"]).rotation_matrix.T @ (pts - np.array(cs["translation"])[:, None])  # 4: -> camera
    return pts.T, np.array(cs["camera_intrinsic"])


def lidar_chain(root, sample_token, nsweeps):
    t = raw_tables(root)
    tok = next(sd["token"] for sd in t["sample_data"].values()
               if sd["sample_token"] == sample_token and sd["is_key_frame"]
               and sd["calibrated_sensor_token"] == "c_LIDAR_TOP")
    out = []
    while tok and len(out) < nsweeps:
        out.append(tok)
        tok = t["sample_data"][tok]["prev"]
    return out


def reference_maps(root, sample_token, factor, nsweeps=1, resize=0.22, crop=(0, 48), final=(128, 352)):
    """(6, fH/d, fW/d) float16 maps by the devkit chain, S K by hand and a Python loop over points."""
    f_h, f_w = final
    S = np.array([[resize, 0, -crop[0]], [0, resize, -crop[1]], [0, 0, 1]])
    maps, counts = [], []
    for cam in CAMS:
        best = {}
        count = 0
        for lidar_tok in lidar_chain(root, sample_token, nsweeps):
            pts, K = devkit_chain_points(root, lidar_tok, f"{sample_token}_{cam}")
            Kp = S @ K
            for x, y, z in pts:
                if z <= 1.0:
                    continue
                u = Kp[0, 0] * (x / z) + Kp[0, 1] * (y / z) + Kp[0, 2]
                v = Kp[1, 0] * (x / z) + Kp[1, 1] * (y / z) + Kp[1, 2]
                if not (0 <= u < f_w and 0 <= v < f_h):
                    continue
                count += 1
                cell = (int(math.floor(v)) // factor, int(math.floor(u)) // factor)
                best[cell] = min(best.get(cell, math.inf), z)
        m = np.zeros((f_h // factor, f_w // factor))
        for (r, c), z in best.items():
            m[r, c] = z
        maps.append(m)
        counts.append(count)
    return np.stack(maps).astype(np.float16), np.array(counts)
