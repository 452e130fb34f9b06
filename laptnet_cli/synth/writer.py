"""Writing the synthetic dataset: files from worker processes, then the 13 tables, maps, splits.

Everything goes into a hidden sibling folder ``.<name>.tmp-<pid>`` that is renamed onto the
output folder only when complete, so an interrupted run never looks like a dataset. Workers
render one key frame each (six JPEGs, the LiDAR key frame and the sweeps before it) and report
per-actor LiDAR point counts and camera visibility; the main process then writes the tables,
sorted and keyed by deterministic tokens, so the output bytes depend on the config alone.
"""

from __future__ import annotations

import glob
import json
import os
import shutil
import time
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path

import cv2
import numpy as np

from laptnet_cli.conventions import CAMERA_CHANNELS, LIDAR_CHANNEL
from laptnet_cli.errors import LaptnetError
from laptnet_cli.geometry import invert_transform, quaternion_from_yaw
from laptnet_cli.outputs import SYNTH_KIND  # the kind of the folder synth writes (spec §8)
from laptnet_cli.runtime import default_workers, pooled_map, task_meter, worker_context
from laptnet_cli.synth.actors import ATTRIBUTES, attribute_of
from laptnet_cli.synth.layout import LOCATIONS, map_expansion
from laptnet_cli.synth.lidar import scan
from laptnet_cli.synth.render import clear_ray_cache, encode_jpeg, points_visible, render_camera, visibility_points
from laptnet_cli.synth.world import SceneWorld, SynthConfig, rng_for, token

ANNOTATION_RANGE = 88.0  # metres from the LiDAR: beyond its 80 m range plus half a bus, so every hit box is annotated
CAMERA_ORDER = CAMERA_CHANNELS  # the sensor table's order and the per-camera random stream index

CATEGORIES = (  # (name, lidarseg index, description)
    ("animal", 1, "All animals, e.g. cats, rats, dogs, deer, birds."),
    ("human.pedestrian.adult", 2, "Adult subcategory."),
    ("human.pedestrian.child", 3, "Child subcategory."),
    ("human.pedestrian.construction_worker", 4, "Construction worker"),
    ("human.pedestrian.personal_mobility", 5, "A small electric or self-propelled vehicle."),
    ("human.pedestrian.police_officer", 6, "Police officer."),
    ("human.pedestrian.stroller", 7, "Strollers."),
    ("human.pedestrian.wheelchair", 8, "Wheelchairs."),
    ("movable_object.barrier", 9, "Temporary road barrier placed in the scene in order to redirect traffic."),
    ("movable_object.debris", 10, "Movable object that is left on the driveable surface."),
    ("movable_object.pushable_pullable", 11, "Objects that a pedestrian may push or pull, e.g. bins."),
    ("movable_object.trafficcone", 12, "All types of traffic cone."),
    ("static_object.bicycle_rack", 13, "Area or device intended to park or secure the bicycles in a row."),
    ("vehicle.bicycle", 14, "Human or electric powered 2-wheeled vehicle designed to travel at lower speeds."),
    ("vehicle.bus.bendy", 15, "Bendy bus subcategory."),
    ("vehicle.bus.rigid", 16, "Rigid bus subcategory."),
    ("vehicle.car", 17, "Vehicle designed primarily for personal use, e.g. sedans, hatch-backs, SUVs."),
    ("vehicle.construction", 18, "Vehicles primarily designed for construction."),
    ("vehicle.emergency.ambulance", 19, "All types of ambulances."),
    ("vehicle.emergency.police", 20, "All types of police vehicles."),
    ("vehicle.motorcycle", 21, "Gasoline or electric powered 2-wheeled vehicle designed to move rapidly."),
    ("vehicle.trailer", 22, "Any vehicle trailer."),
    ("vehicle.truck", 23, "Vehicles primarily designed to haul cargo."),
)
VISIBILITY = (
    ("1", "v0-40", "visibility of whole object is between 0 and 40%"),
    ("2", "v40-60", "visibility of whole object is between 40 and 60%"),
    ("3", "v60-80", "visibility of whole object is between 60 and 80%"),
    ("4", "v80-100", "visibility of whole object is between 80 and 100%"),
)


def visibility_token(fraction: float) -> str:
    """nuScenes visibility bins of the fraction of an object seen in the six cameras."""
    return "1" if fraction < 0.4 else "2" if fraction < 0.6 else "3" if fraction < 0.8 else "4"


def log_of(location: str) -> dict:
    """The log of a location: vehicle, capture date and the logfile name built from them
    (one log per location, like the nuScenes naming ``n015-2018-08-01-15-12-00+0800``)."""
    vehicle, tz = ("n015", "+0800") if location.startswith("singapore") else ("n008", "-0400")
    k = list(LOCATIONS).index(location)
    date = f"2018-08-0{1 + k}"
    return {"logfile": f"{vehicle}-{date}-15-{12 + k:02d}-{(7 * k) % 60:02d}{tz}", "vehicle": vehicle,
            "date_captured": date, "location": location}


def logfile_of(world: SceneWorld) -> str:
    return log_of(world.location)["logfile"]


def lidar_filename(world: SceneWorld, j: int) -> str:
    folder = "samples" if world.is_key[j] else "sweeps"
    return f"{folder}/{LIDAR_CHANNEL}/{logfile_of(world)}__{LIDAR_CHANNEL}__{int(world.lidar_us[j])}.pcd.bin"


def camera_filename(world: SceneWorld, channel: str, k: int) -> str:
    return f"samples/{channel}/{logfile_of(world)}__{channel}__{int(world.camera_us[channel][k])}.jpg"


# -- worker side ----------------------------------------------------------------------------------
# A worker's state: the config, the output folder, the worlds inherited from the parent (fork;
# none with spawn) and the one scene it built itself. Tasks come scene by scene, so a worker
# keeps one self-built world (and render's bounded ray cache) instead of every scene it touched.
_STATE: dict = {"config": None, "root": None, "worlds": {}, "built": {}}


def _init(config: SynthConfig, root: str, worlds=None) -> None:
    _STATE.update(config=config, root=root, worlds=dict(worlds or {}), built={})
    cv2.setNumThreads(1)


def _reset() -> None:
    """Forget the worlds and ray grids (the main process after a one-worker run)."""
    _STATE.update(config=None, root=None, worlds={}, built={})
    clear_ray_cache()


def _world(i: int) -> SceneWorld:
    if i in _STATE["worlds"]:
        return _STATE["worlds"][i]
    if i not in _STATE["built"]:
        _STATE["built"] = {i: SceneWorld(_STATE["config"], i)}
    return _STATE["built"][i]


def lidar_frame(world: SceneWorld, j: int):
    """Points and hit ids of LiDAR frame j of a scene (each frame has its own random stream)."""
    cfg = world.config
    return scan(world, int(world.lidar_us[j]), rng_for(cfg.seed, 10, world.index, j), cfg.lidar_azimuth_steps)


def camera_frame(world: SceneWorld, channel: str, k: int):
    """Image, id buffer, internal scale and primitives of camera ``channel`` at key frame k."""
    cfg = world.config
    prims = world.prims_at(int(world.camera_us[channel][k]))
    rng = rng_for(cfg.seed, 11, world.index, k, CAMERA_ORDER.index(channel))
    img, ids, scale = render_camera(world, channel, k, prims, rng)
    return img, ids, scale, prims


def render_sample(task: tuple[int, int]) -> dict:
    """Write the files of key frame k of scene i; report LiDAR counts and visibility per actor."""
    i, k = task
    world = _world(i)
    cfg = world.config
    root = Path(_STATE["root"])
    nbytes = 0
    files = 0
    key_j = int(world.key_lidar[k])
    first_j = 0 if k == 0 else int(world.key_lidar[k - 1]) + 1
    n_actors = len(world.actors)
    counts = np.zeros(n_actors, dtype=np.int64)
    for j in range(first_j, key_j + 1):
        points, ids = lidar_frame(world, j)
        path = root / lidar_filename(world, j)
        path.parent.mkdir(parents=True, exist_ok=True)
        data = points.astype("<f4").tobytes()
        path.write_bytes(data)
        nbytes += len(data)
        files += 1
        if j == key_j and n_actors:
            counts = np.bincount(ids[ids >= 0], minlength=n_actors)[:n_actors]
    seen, total = None, None
    for channel in CAMERA_ORDER:
        img, ids, scale, prims = camera_frame(world, channel, k)
        data = encode_jpeg(img, cfg.jpeg_quality)
        path = root / camera_filename(world, channel, k)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(data)
        nbytes += len(data)
        files += 1
        pts, owner = visibility_points(prims, n_actors)
        c_from_g = invert_transform(world.global_from_sensor(channel, int(world.camera_us[channel][k])))
        vis = points_visible(pts, owner, ids, c_from_g, world.rig[channel].intrinsic, scale)
        seen = vis if seen is None else (seen | vis)
        total = owner
    fraction = np.zeros(n_actors)
    if n_actors and total is not None and len(total):
        fraction = np.bincount(total, weights=seen.astype(float), minlength=n_actors) / np.maximum(
            np.bincount(total, minlength=n_actors), 1)
    return {"scene": i, "sample": k, "lidar_pts": counts.tolist(), "visibility": fraction.tolist(),
            "bytes": nbytes, "files": files}


# -- main side -------------------------------------------------------------------------------------
def _dump(path: Path, records) -> int:
    text = json.dumps(records, indent=0, ensure_ascii=False)
    path.write_text(text, encoding="utf-8")
    return len(text.encode("utf-8"))


def _tables(cfg: SynthConfig, worlds: list[SceneWorld], results: dict) -> dict[str, list]:
    def tok(kind, key):
        return token(cfg.seed, kind, key)

    t = {name: [] for name in ("attribute", "calibrated_sensor", "category", "ego_pose", "instance", "log", "map",
                               "sample", "sample_annotation", "sample_data", "scene", "sensor", "visibility")}
    t["category"] = [{"token": tok("category", n), "name": n, "description": d, "index": idx}
                     for n, idx, d in CATEGORIES]
    cat_tok = {c["name"]: c["token"] for c in t["category"]}
    t["attribute"] = [{"token": tok("attribute", n), "name": n, "description": n.replace(".", ": ").replace("_", " ")}
                      for n in ATTRIBUTES]
    attr_tok = {a["name"]: a["token"] for a in t["attribute"]}
    t["visibility"] = [{"token": v, "level": lvl, "description": d} for v, lvl, d in VISIBILITY]
    channels = CAMERA_ORDER + (LIDAR_CHANNEL,)
    t["sensor"] = [{"token": tok("sensor", ch), "channel": ch, "modality": "lidar" if ch == LIDAR_CHANNEL else "camera"}
                   for ch in channels]
    sensor_tok = {s["channel"]: s["token"] for s in t["sensor"]}

    logs = {}
    for w in worlds:
        if w.location not in logs:
            logs[w.location] = {"token": tok("log", w.location), **log_of(w.location)}
    t["log"] = list(logs.values())
    t["map"] = [{"token": LOCATIONS[loc], "log_tokens": [log["token"]], "category": "semantic_prior",
                 "filename": f"maps/{LOCATIONS[loc]}.png"} for loc, log in logs.items()]

    for w in worlds:
        i = w.index
        n_key = len(w.sample_us)
        sample_tok = [tok("sample", (i, k)) for k in range(n_key)]
        t["scene"].append({"token": w.token, "log_token": logs[w.location]["token"], "nbr_samples": n_key,
                           "first_sample_token": sample_tok[0], "last_sample_token": sample_tok[-1],
                           "name": w.name, "description": w.description})
        for k in range(n_key):
            t["sample"].append({"token": sample_tok[k], "timestamp": int(w.sample_us[k]), "scene_token": w.token,
                                "prev": sample_tok[k - 1] if k else "",
                                "next": sample_tok[k + 1] if k + 1 < n_key else ""})
        cs_tok = {}
        for ch in channels:
            s = w.rig[ch]
            cs_tok[ch] = tok("calibrated_sensor", (i, ch))
            t["calibrated_sensor"].append({
                "token": cs_tok[ch], "sensor_token": sensor_tok[ch], "translation": [float(v) for v in s.translation],
                "rotation": [float(v) for v in s.rotation],
                "camera_intrinsic": [] if s.intrinsic is None else [[float(v) for v in r] for r in s.intrinsic],
            })

        def add_sd(sd_tok, us, ch, k_sample, key, filename, prev, nxt, width, height,
                   w=w, sample_tok=sample_tok, cs_tok=cs_tok):  # this scene's
            translation, rotation = w.ego_pose(us)
            t["ego_pose"].append({"token": sd_tok, "timestamp": int(us), "rotation": [float(v) for v in rotation],
                                  "translation": [float(v) for v in translation]})
            t["sample_data"].append({
                "token": sd_tok, "sample_token": sample_tok[k_sample], "ego_pose_token": sd_tok,
                "calibrated_sensor_token": cs_tok[ch], "timestamp": int(us),
                "fileformat": "pcd" if ch == LIDAR_CHANNEL else "jpg", "is_key_frame": bool(key),
                "height": height, "width": width, "filename": filename, "prev": prev, "next": nxt,
            })

        n_lidar = len(w.lidar_us)
        lid_tok = [tok("sample_data", (i, LIDAR_CHANNEL, j)) for j in range(n_lidar)]
        for j in range(n_lidar):
            k_next = int(np.searchsorted(w.key_lidar, j))  # sweeps belong to the next key frame
            add_sd(lid_tok[j], int(w.lidar_us[j]), LIDAR_CHANNEL, k_next, bool(w.is_key[j]), lidar_filename(w, j),
                   lid_tok[j - 1] if j else "", lid_tok[j + 1] if j + 1 < n_lidar else "", 0, 0)
        W, H = cfg.image_size
        for ch in CAMERA_ORDER:
            cam_tok = [tok("sample_data", (i, ch, k)) for k in range(n_key)]
            for k in range(n_key):
                add_sd(cam_tok[k], int(w.camera_us[ch][k]), ch, k, True, camera_filename(w, ch, k),
                       cam_tok[k - 1] if k else "", cam_tok[k + 1] if k + 1 < n_key else "", W, H)

        # Annotations: every actor within range of the ego, over its first..last in-range samples.
        lidar_keys = w.key_lidar
        boxes = [w.boxes_at(int(w.sample_us[k])) for k in range(n_key)]
        ego_xy = np.array([w.global_from_sensor(LIDAR_CHANNEL, int(w.lidar_us[j]))[:2, 3] for j in lidar_keys])
        for a_idx, actor in enumerate(w.actors):
            dist = np.array([np.hypot(*(boxes[k][0][a_idx, :2] - ego_xy[k])) for k in range(n_key)])
            inr = np.flatnonzero(dist <= ANNOTATION_RANGE)
            if len(inr) == 0:
                continue
            ks = list(range(int(inr[0]), int(inr[-1]) + 1))
            inst_tok = tok("instance", (i, a_idx))
            ann_tok = [tok("sample_annotation", (i, a_idx, k)) for k in ks]
            t["instance"].append({"token": inst_tok, "category_token": cat_tok[actor.category],
                                  "nbr_annotations": len(ks), "first_annotation_token": ann_tok[0],
                                  "last_annotation_token": ann_tok[-1]})
            for n, k in enumerate(ks):
                centre, yaw = boxes[k][0][a_idx], boxes[k][1][a_idx]
                res = results[(i, k)]
                moving = bool(actor.moving(w.seconds(int(w.sample_us[k]))))
                attr = attribute_of(actor, moving)
                t["sample_annotation"].append({
                    "token": ann_tok[n], "sample_token": sample_tok[k], "instance_token": inst_tok,
                    "visibility_token": visibility_token(res["visibility"][a_idx]),
                    "attribute_tokens": [attr_tok[attr]] if attr else [],
                    "translation": [float(v) for v in centre], "size": [float(v) for v in actor.size],
                    "rotation": [float(v) for v in quaternion_from_yaw(float(yaw))],
                    "prev": ann_tok[n - 1] if n else "", "next": ann_tok[n + 1] if n + 1 < len(ks) else "",
                    "num_lidar_pts": int(res["lidar_pts"][a_idx]), "num_radar_pts": 0,
                })
    return t




def _check_out_dir(out: Path, overwrite: bool) -> None:
    """A new or empty folder, or (with ``overwrite``) a dataset that synth wrote; never anything else."""
    from laptnet_cli.outputs import check_output_folder, is_empty

    check_output_folder(out, SYNTH_KIND, "--out", overwrite=overwrite, command="synth")
    if out.is_dir() and not is_empty(out) and not overwrite:
        raise LaptnetError(f"--out {out}: holds a synthetic dataset written by laptnet synth; pass --overwrite to "
                           "replace it or choose a new folder (nothing was written)")
    if not out.parent.exists():
        raise LaptnetError(f"--out {out}: parent folder {out.parent} does not exist")


def _remove_stale_temporaries(out: Path) -> None:
    """Delete the temporary folders ``.<name>.tmp-PID`` beside ``out`` that killed synth runs left (their
    pid is gone); only names of this exact shape, which nothing but synth writes."""
    from laptnet_cli.shards import pid_alive

    prefix = f".{out.name}.tmp-"
    for path in out.parent.glob(f"{glob.escape(prefix)}*"):
        pid = path.name[len(prefix):]
        if pid.isdigit() and int(pid) != os.getpid() and not pid_alive(int(pid)) and path.is_dir() and \
                time.time() - path.stat().st_mtime > 60:  # another machine's run on shared storage: not stale yet
            shutil.rmtree(path, ignore_errors=True)


def generate(cfg: SynthConfig, out_dir, *, progress: bool = True, workers: int | None = None,
             overwrite: bool = False) -> dict:
    """Generate the dataset of ``cfg`` into ``out_dir`` (see the package docstring)."""
    start = time.perf_counter()
    out = Path(out_dir).expanduser().absolute()
    _check_out_dir(out, overwrite)
    _remove_stale_temporaries(out)
    tmp = out.parent / f".{out.name}.tmp-{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir()
    try:
        worlds = [SceneWorld(cfg, i) for i in range(cfg.scenes)]
        tasks = [(i, k) for i in range(cfg.scenes) for k in range(cfg.samples_per_scene)]
        workers = max(1, min(int(default_workers(workers)), len(tasks)))
        results = {}
        # In-process, or workers that inherit the built worlds through fork (spawn: each rebuilds its own).
        inherit = workers == 1 or worker_context().get_start_method() == "fork"
        init_worlds = {w.index: w for w in worlds} if inherit else None
        with task_meter("synth", len(tasks), None, progress) as meter:
            try:
                for res in pooled_map(render_sample, tasks, workers, _init, (cfg, str(tmp), init_worlds), reset=_reset):
                    results[(res["scene"], res["sample"])] = res
                    meter.advance()
            except BrokenProcessPool:
                raise LaptnetError(f"--out {out}: a worker process died (killed, or out of memory?); "
                                   "nothing was written, run the command again") from None

        # Maps: expansion JSON per location, a placeholder semantic-prior png per map record.
        maps = tmp / "maps"
        (maps / "expansion").mkdir(parents=True)
        locations = sorted({w.location for w in worlds})
        n_bytes = sum(r["bytes"] for r in results.values())
        n_files = sum(r["files"] for r in results.values())
        for loc in locations:
            town = worlds[[w.location for w in worlds].index(loc)].town
            data = map_expansion(town, lambda kind, key: token(cfg.seed, f"map.{kind}", key))
            n_bytes += _dump(maps / "expansion" / f"{loc}.json", data)
            ok, png = cv2.imencode(".png", np.zeros((8, 8), np.uint8))
            if not ok:
                raise LaptnetError(f"--out {out}: could not encode the placeholder map png")
            (maps / f"{LOCATIONS[loc]}.png").write_bytes(png.tobytes())
            n_bytes += len(png)
            n_files += 2

        tables = _tables(cfg, worlds, results)
        table_dir = tmp / cfg.version
        table_dir.mkdir()
        for name, records in tables.items():
            n_bytes += _dump(table_dir / f"{name}.json", records)
        splits = {"train": [w.name for w in worlds if w.split == "train"],
                  "val": [w.name for w in worlds if w.split == "val"]}
        n_bytes += _dump(table_dir / "splits.json", splits)
        n_files += len(tables) + 1  # the tables and splits.json

        from laptnet_cli.outputs import mark_folder

        mark_folder(tmp, SYNTH_KIND)
        if out.exists():
            shutil.rmtree(out)
        os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    seconds = time.perf_counter() - start
    return {
        "dataroot": str(out), "version": cfg.version, "seed": cfg.seed, "scenes": cfg.scenes,
        "samples": len(tables["sample"]), "sample_data": len(tables["sample_data"]),
        "annotations": len(tables["sample_annotation"]), "instances": len(tables["instance"]),
        "locations": locations, "descriptions": [w.description for w in worlds],
        "scene_list": [{"name": w.name, "split": w.split, "description": w.description} for w in worlds],
        "splits": {k: len(v) for k, v in splits.items()}, "files": n_files, "bytes": n_bytes,
        "seconds": round(seconds, 2), "workers": workers, "image_size": list(cfg.image_size),
    }
