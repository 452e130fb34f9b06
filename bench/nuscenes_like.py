"""A nuScenes-like dataset for the preprocessing benchmarks (bench only; not laptnet synth).

``laptnet synth`` renders small worlds for the tests; its tables hold only the key-frame camera
readings, one calibration per scene and its LiDAR ~29.5k points per sweep in beam order. The real
nuScenes differs in what the preprocessing stages touch, and this generator reproduces that
(tables and LiDAR files only: no images, which precompute-depth does not read):

- LiDAR: an HDL-32E-like sweep, 32 beams at -30.67 .. +10.67 degrees in the *interleaved* laser
  order of the HDL-32E (-30.67, -9.33, -29.33, -8.00, ...; the ``ring`` column is the laser
  number), 1085 azimuth steps, firing order (azimuth by azimuth, the 32 lasers of a column
  together), ~34.7k points per file of which ~20k land in the six 128 x 352 preprocessed images;
  returns on the ground, on walls 8-45 m away and on car-sized boxes, ~0.5 % dropouts;
- tables: many scenes of 40 key frames, 20 Hz LiDAR with the 9 sweeps between key frames, 12 Hz
  cameras with their ~5 sweeps between key frames, five 13 Hz radars; one ego_pose per
  sample_data; one calibrated_sensor record per scene and sensor (as nuScenes: 12 per scene),
  the values shared by the scenes of one log and perturbed between logs; ~30 boxes per sample;
- six 1600 x 900 cameras with nuScenes-like calibrations (CAM_BACK f = 809, the others ~1266);
  camera key frames up to ~40 ms from the LiDAR's, at poses of a car driving 4-10 m/s far from
  the origin.

``python bench/nuscenes_like.py OUT --scenes 18`` writes ``OUT/v1.0-nulike`` (or use
:func:`generate` from a bench). ``--versions 6,18`` writes one table folder per size
(``v1.0-nulike-6``, ``v1.0-nulike-18``), sharing the files of the first scenes.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import time
from pathlib import Path

import numpy as np

CAMERAS = ("CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_BACK_RIGHT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_FRONT_LEFT")
RADARS = ("RADAR_FRONT", "RADAR_FRONT_LEFT", "RADAR_FRONT_RIGHT", "RADAR_BACK_LEFT", "RADAR_BACK_RIGHT")
#: channel: (yaw degrees, translation in the ego frame, focal length)
CAM_RIG = {
    "CAM_FRONT": (0.0, (1.70, 0.016, 1.511), 1266.4),
    "CAM_FRONT_RIGHT": (-55.0, (1.55, -0.49, 1.50), 1260.6),
    "CAM_BACK_RIGHT": (-110.0, (1.05, -0.48, 1.56), 1259.5),
    "CAM_BACK": (180.0, (0.03, 0.00, 1.58), 809.2),
    "CAM_BACK_LEFT": (110.0, (1.04, 0.48, 1.56), 1256.7),
    "CAM_FRONT_LEFT": (55.0, (1.52, 0.49, 1.51), 1272.6),
}
#: HDL-32E lasers in firing order (laser number = index): interleaved elevations, degrees
HDL32_ELEVATIONS = np.array([-30.67, -9.33, -29.33, -8.00, -28.00, -6.67, -26.67, -5.33, -25.33, -4.00, -24.00,
                             -2.67, -22.67, -1.33, -21.33, 0.00, -20.00, 1.33, -18.67, 2.67, -17.33, 4.00, -16.00,
                             5.33, -14.67, 6.67, -13.33, 8.00, -12.00, 9.33, -10.67, 10.67])
SAMPLES_PER_SCENE = 40
LIDAR_PER_KEY = 10  # 20 Hz LiDAR, 2 Hz key frames
CAMERA_HZ, RADAR_HZ = 12.0, 13.0
CATEGORIES = ("vehicle.car", "vehicle.truck", "human.pedestrian.adult", "movable_object.barrier")


def _tok(*key) -> str:
    return hashlib.md5(json.dumps(key).encode()).hexdigest()


def _quat_yaw(yaw: float) -> list:
    return [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]


def _quat_mul(a, b) -> list:
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return [aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw]


#: camera frame (x right, y down, z forward) -> ego frame of a forward-looking camera, as a quaternion
_CAM_BASE_Q = [0.5, -0.5, 0.5, -0.5]


def _rot(q) -> np.ndarray:
    w, x, y, z = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def _write_png(path: Path) -> None:
    import cv2

    cv2.imwrite(str(path), np.zeros((8, 8), np.uint8))


def lidar_points(rng: np.random.Generator, n_az: int = 1085) -> np.ndarray:
    """(N, 5) float32 x, y, z, intensity, ring of one sweep in the LIDAR_TOP frame (x right, y
    forward, z up, as nuScenes' LIDAR_TOP), in firing order."""
    elev = np.radians(HDL32_ELEVATIONS)[None, :]  # (1, 32): laser order within a column
    az = rng.uniform(0, 2 * np.pi / n_az) + np.arange(n_az)[:, None] * (2 * np.pi / n_az)  # (n_az, 1)
    ce, se = np.cos(elev), np.sin(elev)
    dirs = np.stack(np.broadcast_arrays(ce * np.cos(az), ce * np.sin(az), se), -1)  # (n_az, 32, 3)
    horiz = ce + 0 * az
    # walls: a piecewise-constant range per ~6 degrees of azimuth, 8-45 m
    sector = (np.arange(n_az) * 60 // n_az)
    wall_r = rng.uniform(8, 45, 60)[sector][:, None]
    t_wall = wall_r / horiz
    with np.errstate(divide="ignore"):
        t_ground = np.where(se < 0, -1.84 / se, np.inf) + 0 * az
    t = np.minimum(t_wall, t_ground)
    # car-sized obstacles: a few azimuth windows with a nearer return below 1.5 m above the ground
    for _ in range(12):
        a0 = rng.integers(0, n_az)
        width = rng.integers(10, 60)
        rows = (np.arange(a0, a0 + width) % n_az)
        r_box = rng.uniform(4, 30)
        t_box = r_box / horiz[rows]
        z_box = t_box * se[0]
        hit = (z_box > -1.84) & (z_box < -0.3)
        t[rows] = np.where(hit & (t_box < t[rows]), t_box, t[rows])
    t = t * rng.uniform(0.998, 1.002, t.shape)
    keep = (t < 70) & (rng.random(t.shape) > 0.005)
    pts = dirs[keep] * t[keep, None]
    ring = np.broadcast_to(np.arange(32, dtype=np.float32)[None, :], t.shape)[keep]
    intensity = rng.integers(0, 100, len(pts)).astype(np.float32)
    return np.column_stack([pts, intensity, ring]).astype(np.float32)


def generate(out, scenes: int = 18, versions=None, seed: int = 0, progress: bool = True) -> dict:
    """Write the LiDAR key-frame files and the tables of ``scenes`` scenes under ``out``.

    ``versions``: scene counts, one table folder ``v1.0-nulike-<n>`` each (the first n scenes);
    default one folder ``v1.0-nulike`` of all. Returns ``{version: samples}``.
    """
    out = Path(out)
    rng = np.random.default_rng(seed)
    start = time.perf_counter()
    t = {name: [] for name in ("attribute", "calibrated_sensor", "category", "ego_pose", "instance", "log", "map",
                               "sample", "sample_annotation", "sample_data", "scene", "sensor", "visibility")}
    t["category"] = [{"token": _tok("category", c), "name": c, "description": c} for c in CATEGORIES]
    t["attribute"] = [{"token": _tok("attribute", "vehicle.parked"), "name": "vehicle.parked", "description": ""}]
    t["visibility"] = [{"token": str(v), "level": f"v{v}", "description": ""} for v in range(1, 5)]
    channels = ("LIDAR_TOP",) + CAMERAS + RADARS
    modality = {ch: "lidar" if ch == "LIDAR_TOP" else "camera" if ch.startswith("CAM") else "radar" for ch in channels}
    t["sensor"] = [{"token": _tok("sensor", ch), "channel": ch, "modality": modality[ch]} for ch in channels]
    (out / "samples" / "LIDAR_TOP").mkdir(parents=True, exist_ok=True)
    (out / "maps").mkdir(exist_ok=True)
    scene_rows = []  # (first index into each table) per scene, to cut the smaller versions
    for s in range(scenes):
        log = s // 4  # four scenes per log, like nuScenes' logs of a drive
        if s % 4 == 0:
            log_tok = _tok("log", log)
            t["log"].append({"token": log_tok, "logfile": f"log-{log}", "vehicle": "n015",
                             "date_captured": "2018-07-24", "location": "singapore-onenorth"})
            t["map"].append({"token": _tok("map", log), "log_tokens": [log_tok], "category": "semantic_prior",
                             "filename": f"maps/{log}.png"})
            _write_png(out / "maps" / f"{log}.png")  # the devkit's NuScenes() wants the map file
            lrng = np.random.default_rng((seed, log))
            perturb = {ch: (lrng.normal(0, 2e-3, 3), lrng.normal(0, 5e-3, 3), lrng.normal(0, 2.0)) for ch in channels}
        scene_rows.append({k: len(v) for k, v in t.items()})
        scene_tok = _tok("scene", s)
        cs_tok = {}
        for ch in channels:
            dq, dt, df = perturb[ch]
            if ch == "LIDAR_TOP":
                q = _quat_mul(_quat_yaw(-math.pi / 2), [1.0, *(0.5 * dq)])
                tr, intr = [0.986 + dt[0], dt[1], 1.840 + dt[2]], []
            elif ch.startswith("CAM"):
                yaw, pos, f = CAM_RIG[ch]
                q = _quat_mul(_quat_mul(_quat_yaw(math.radians(yaw)), [1.0, *(0.5 * dq)]), _CAM_BASE_Q)
                tr = [p + d for p, d in zip(pos, dt, strict=True)]
                f = f + df
                intr = [[f, 0.0, 816.3 + 3 * dq[0] * 1e3], [0.0, f, 491.5 + 3 * dq[1] * 1e3], [0.0, 0.0, 1.0]]
            else:
                q, tr, intr = _quat_yaw(0.0), [3.4, 0.0, 0.5], []
            n = math.sqrt(sum(v * v for v in q))
            cs_tok[ch] = _tok("calibrated_sensor", s, ch)
            t["calibrated_sensor"].append({"token": cs_tok[ch], "sensor_token": _tok("sensor", ch),
                                           "translation": [float(v) for v in tr],
                                           "rotation": [float(v) / n for v in q], "camera_intrinsic": intr})
        # the drive: a curve far from the origin
        x0, y0, h0 = rng.uniform(300, 2000), rng.uniform(300, 2000), rng.uniform(-math.pi, math.pi)
        speed, turn = rng.uniform(4, 10), rng.uniform(-0.05, 0.05)
        t0 = 1532402927000000 + s * 30_000_000

        def pose(us, x0=x0, y0=y0, h0=h0, speed=speed, turn=turn, t0=t0):
            sec = (us - t0) * 1e-6
            h = h0 + turn * sec
            x = x0 + speed * (math.sin(h) - math.sin(h0)) / turn if turn else x0 + speed * sec * math.cos(h0)
            y = y0 - speed * (math.cos(h) - math.cos(h0)) / turn if turn else y0 + speed * sec * math.sin(h0)
            pitch = 0.01 * math.sin(sec)
            q = _quat_mul(_quat_yaw(h), [math.cos(pitch / 2), 0.0, math.sin(pitch / 2), 0.0])
            return [x, y, 0.0 + 0.02 * math.sin(3 * sec)], q

        n_key = SAMPLES_PER_SCENE
        key_us = [t0 + 500_000 * k + int(rng.integers(-2000, 2000)) for k in range(n_key)]
        sample_tok = [_tok("sample", s, k) for k in range(n_key)]
        t["scene"].append({"token": scene_tok, "log_token": log_tok, "nbr_samples": n_key,
                           "first_sample_token": sample_tok[0], "last_sample_token": sample_tok[-1],
                           "name": f"scene-{s:04d}", "description": "nuScenes-like, bench"})
        for k in range(n_key):
            t["sample"].append({"token": sample_tok[k], "timestamp": key_us[k], "scene_token": scene_tok,
                                "prev": sample_tok[k - 1] if k else "",
                                "next": sample_tok[k + 1] if k + 1 < n_key else ""})

        def add_chain(ch, times, keys, filename, s=s, key_us=key_us, n_key=n_key, sample_tok=sample_tok,
                      cs_tok=cs_tok, pose=pose):  # this scene's
            toks = [_tok("sample_data", s, ch, j) for j in range(len(times))]
            for j, us in enumerate(times):
                # a key frame belongs to its sample, a sweep to the next key frame
                k = keys[j] if j in keys else min(int(np.searchsorted(key_us, us)), n_key - 1)
                tr, q = pose(us)
                t["ego_pose"].append({"token": toks[j], "timestamp": int(us), "rotation": q, "translation": tr})
                cam = ch.startswith("CAM")
                t["sample_data"].append({
                    "token": toks[j], "sample_token": sample_tok[k], "ego_pose_token": toks[j],
                    "calibrated_sensor_token": cs_tok[ch], "timestamp": int(us),
                    "fileformat": "pcd" if ch == "LIDAR_TOP" else "jpg" if cam else "pcd",
                    "is_key_frame": j in keys, "height": 900 if cam else 0, "width": 1600 if cam else 0,
                    "filename": filename(j, us, j in keys), "prev": toks[j - 1] if j else "",
                    "next": toks[j + 1] if j + 1 < len(times) else ""})

        lidar_us = [key_us[0] + (j - LIDAR_PER_KEY * (j // LIDAR_PER_KEY)) * 50_000 + (key_us[j // LIDAR_PER_KEY]
                    - key_us[0]) for j in range(n_key * LIDAR_PER_KEY)]
        lidar_keys = {LIDAR_PER_KEY * k: k for k in range(n_key)}
        add_chain("LIDAR_TOP", lidar_us, lidar_keys,
                  lambda j, us, key: f"{'samples' if key else 'sweeps'}/LIDAR_TOP/nulike__LIDAR_TOP__{us}.pcd.bin")
        for k in range(n_key):
            path = out / "samples" / "LIDAR_TOP" / f"nulike__LIDAR_TOP__{lidar_us[LIDAR_PER_KEY * k]}.pcd.bin"
            if not path.exists():
                lidar_points(np.random.default_rng((seed, s, k))).tofile(path)
        for c, ch in enumerate(CAMERAS):  # 12 Hz; the key frame is the reading nearest the LiDAR's pass
            step = 1e6 / CAMERA_HZ
            cam_us, keys = [], {}
            for k in range(n_key):
                key_t = key_us[k] + int(8_000 + 6_500 * c)  # the LiDAR sweeps past the cameras in turn
                if k:
                    between = np.arange(cam_us[-1] + step, key_t - step / 2, step).astype(np.int64).tolist()
                    cam_us += between
                keys[len(cam_us)] = k
                cam_us.append(key_t)
            add_chain(ch, cam_us, keys, lambda j, us, key, ch=ch: f"{'samples' if key else 'sweeps'}/{ch}/"
                                                                  f"nulike__{ch}__{us}.jpg")
        for ch in RADARS:
            step = 1e6 / RADAR_HZ
            rad_us = [key_us[0] + int(j * step) for j in range(int((key_us[-1] - key_us[0]) / step) + 1)]
            keys = {int(np.argmin(np.abs(np.array(rad_us) - u))): k for k, u in enumerate(key_us)}
            add_chain(ch, rad_us, keys, lambda j, us, key, ch=ch: f"{'samples' if key else 'sweeps'}/{ch}/"
                                                                  f"nulike__{ch}__{us}.pcd")
        for a in range(30):  # boxes
            inst = _tok("instance", s, a)
            cat = CATEGORIES[a % len(CATEGORIES)]
            anns = [_tok("ann", s, a, k) for k in range(n_key)]
            t["instance"].append({"token": inst, "category_token": _tok("category", cat), "nbr_annotations": n_key,
                                  "first_annotation_token": anns[0], "last_annotation_token": anns[-1]})
            ox, oy = rng.uniform(-40, 40, 2)
            for k in range(n_key):
                tr, _ = pose(key_us[k])
                t["sample_annotation"].append({
                    "token": anns[k], "sample_token": sample_tok[k], "instance_token": inst,
                    "visibility_token": "4", "attribute_tokens": [],
                    "translation": [tr[0] + ox, tr[1] + oy, 0.8], "size": [1.9, 4.5, 1.6], "rotation": _quat_yaw(0.3),
                    "prev": anns[k - 1] if k else "", "next": anns[k + 1] if k + 1 < n_key else "",
                    "num_lidar_pts": 10, "num_radar_pts": 0})
        if progress:
            print(f"\rnuScenes-like: scene {s + 1}/{scenes} ({time.perf_counter() - start:.0f} s)", end="", flush=True)
    if progress:
        print()
    scene_rows.append({k: len(v) for k, v in t.items()})
    made = {}
    for n in (versions or [None]):
        name = "v1.0-nulike" if n is None else f"v1.0-nulike-{n}"
        cut = scene_rows[scenes if n is None else min(n, scenes)]
        folder = out / name
        folder.mkdir(parents=True, exist_ok=True)
        for table, records in t.items():
            per_scene = table not in ("category", "attribute", "visibility", "sensor")
            (folder / f"{table}.json").write_text(json.dumps(records[: cut[table]] if per_scene else records))
        made[name] = cut["sample"]
    return made


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out")
    parser.add_argument("--scenes", type=int, default=18)
    parser.add_argument("--versions", help="comma-separated scene counts, one table folder each")
    args = parser.parse_args()
    versions = [int(v) for v in args.versions.split(",")] if args.versions else None
    print(generate(args.out, args.scenes, versions))


if __name__ == "__main__":
    main()
