"""Loading a nuScenes-format folder at v1.0-trainval scale: laptnet's reader vs a devkit-style load.

Writes tables with the record counts of v1.0-trainval times --scale (1.0: 2.63 M sample_data and
ego_pose records, 1.17 M annotations, 34149 samples) into a temporary folder, then loads them in
fresh subprocesses: the straightforward baseline (json.load every table into token -> record dicts
plus the devkit's reverse index), ``NuScenesDataset`` building its index, and ``NuScenesDataset``
again served from its index cache (what every later command on the same folder gets). Prints
seconds and peak memory (max RSS) of each and the ratios. Measures only; asserts nothing.

    python bench/bench_reader.py --scale 0.1
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

TRAINVAL = {"scene": 850, "sample": 34149, "sample_data": 2631083, "sample_annotation": 1166187, "instance": 64386}
CHANNELS = ["CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_FRONT_LEFT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_BACK_RIGHT",
            "LIDAR_TOP", "RADAR_FRONT", "RADAR_FRONT_LEFT", "RADAR_FRONT_RIGHT", "RADAR_BACK_LEFT", "RADAR_BACK_RIGHT"]


def tok(prefix: str, i: int) -> str:
    return f"{prefix}{i:031x}"[:32]


def write_tables(vdir: Path, scale: float) -> dict:
    vdir.mkdir(parents=True)
    n_scene = max(2, int(TRAINVAL["scene"] * scale))
    n_sample = max(4, int(TRAINVAL["sample"] * scale))
    n_sd = max(n_sample * 12, int(TRAINVAL["sample_data"] * scale))
    n_ann = int(TRAINVAL["sample_annotation"] * scale)
    n_inst = max(1, int(TRAINVAL["instance"] * scale))
    q = [1.0, 0.0, 0.0, 0.0]

    def dump(name, recs):
        (vdir / f"{name}.json").write_text(json.dumps(recs, indent=0))

    dump("sensor", [{"token": tok("s", i), "channel": c, "modality": "camera" if c.startswith("CAM") else
                     ("lidar" if c == "LIDAR_TOP" else "radar")} for i, c in enumerate(CHANNELS)])
    dump("calibrated_sensor", [{"token": tok("c", i), "sensor_token": tok("s", i), "translation": [1.0, 0.0, 1.5],
                                "rotation": q, "camera_intrinsic": [[1266.4, 0, 816.3], [0, 1266.4, 491.5], [0, 0, 1]]
                                if CHANNELS[i].startswith("CAM") else []} for i in range(12)])
    dump("category", [{"token": "cat0", "name": "vehicle.car", "description": ""}])
    dump("attribute", [])
    dump("visibility", [{"token": str(i), "level": "", "description": ""} for i in range(1, 5)])
    dump("instance", [{"token": tok("i", i), "category_token": "cat0", "nbr_annotations": 1} for i in range(n_inst)])
    dump("log", [{"token": "log0", "location": "boston-seaport", "logfile": "n008", "vehicle": "n008",
                  "date_captured": ""}])
    dump("map", [{"token": "m0", "category": "semantic_prior", "filename": "", "log_tokens": ["log0"]}])
    per_scene = n_sample // n_scene
    dump("scene", [{"token": tok("sc", i), "name": f"scene-{i:04d}",
                    "description": "Night, rain" if i % 7 == 0 else "Day", "log_token": "log0",
                    "nbr_samples": per_scene} for i in range(n_scene)])
    dump("sample", [{"token": tok("sa", i), "timestamp": 1_000_000 + 500_000 * i,
                     "scene_token": tok("sc", min(i // per_scene, n_scene - 1)), "prev": "", "next": ""}
                    for i in range(n_sample)])
    sds = []
    for i in range(n_sd):
        sample = i % n_sample
        channel = (i // n_sample) % 12
        key = i < n_sample * 12
        sds.append({"token": tok("sd", i), "sample_token": tok("sa", sample), "ego_pose_token": tok("sd", i),
                    "calibrated_sensor_token": tok("c", channel), "timestamp": 1_000_000 + i, "fileformat": "jpg",
                    "is_key_frame": key, "height": 900, "width": 1600,
                    "filename": f"samples/{CHANNELS[channel]}/{i}.jpg", "prev": "", "next": ""})
    dump("sample_data", sds)
    dump("ego_pose", [{"token": s["token"], "timestamp": s["timestamp"], "rotation": q,
                       "translation": [1000.5, 2000.25, 0.0]} for s in sds])
    del sds
    dump("sample_annotation", [{"token": tok("a", i), "sample_token": tok("sa", i % n_sample),
                                "instance_token": tok("i", i % n_inst), "visibility_token": str(1 + i % 4),
                                "attribute_tokens": [], "translation": [1000.0, 2000.0, 1.0], "size": [2.0, 4.5, 1.6],
                                "rotation": q, "num_lidar_pts": 5, "num_radar_pts": 0, "prev": "", "next": ""}
                               for i in range(n_ann)])
    return {"scene": n_scene, "sample": n_sample, "sample_data": n_sd, "sample_annotation": n_ann}


BASELINE = r"""
import json, sys
from pathlib import Path
vdir = Path(sys.argv[1])
names = ["category", "attribute", "visibility", "instance", "sensor", "calibrated_sensor", "ego_pose", "log", "scene",
         "sample", "sample_data", "sample_annotation", "map"]
tables = {n: json.loads((vdir / f"{n}.json").read_text()) for n in names}
index = {n: {r["token"]: r for r in recs} for n, recs in tables.items()}
for sd in tables["sample_data"]:  # the devkit's reverse index
    cs = index["calibrated_sensor"][sd["calibrated_sensor_token"]]
    sd["channel"] = index["sensor"][cs["sensor_token"]]["channel"]
    if sd["is_key_frame"]:
        index["sample"][sd["sample_token"]].setdefault("data", {})[sd["channel"]] = sd["token"]
for ann in tables["sample_annotation"]:
    index["sample"][ann["sample_token"]].setdefault("anns", []).append(ann["token"])
"""

LAPTNET = r"""
import sys
from laptnet_cli.nuscenes import NuScenesDataset
ds = NuScenesDataset(sys.argv[1], sys.argv[2])
assert ds.from_cache == (sys.argv[3] == "cached")
"""


def timed(code: str, *args: str) -> tuple[float, float]:
    start = time.perf_counter()
    # VmHWM is the peak RSS of this process image (ru_maxrss would include the parent's at fork)
    wrapper = code + "\nprint([l.split()[1] for l in open('/proc/self/status') if l.startswith('VmHWM')][0])"
    out = subprocess.run([sys.executable, "-c", wrapper, *args], check=True, capture_output=True, text=True).stdout
    return time.perf_counter() - start, int(out.split()[-1]) / 1024 / 1024


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scale", type=float, default=0.1, help="fraction of v1.0-trainval record counts (default "
                                                                 "0.1)")
    parser.add_argument("--repeat", type=int, default=1, help="loads per implementation; the best is kept")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        vdir = Path(tmp) / "v1.0-bench"
        t0 = time.perf_counter()
        counts = write_tables(vdir, args.scale)
        size = sum(p.stat().st_size for p in vdir.iterdir()) / 1e6
        print(f"tables: {counts} ({size:.0f} MB, written in {time.perf_counter() - t0:.1f} s)")
        base = min((timed(BASELINE, str(vdir)) for _ in range(args.repeat)), key=lambda r: r[0])
        os.environ["LAPTNET_CACHE_DIR"] = str(Path(tmp) / "cache")
        runs = []
        for _ in range(args.repeat):
            shutil.rmtree(Path(tmp) / "cache", ignore_errors=True)
            runs.append((timed(LAPTNET, tmp, "v1.0-bench", "fresh"), timed(LAPTNET, tmp, "v1.0-bench", "cached")))
        ours = min((r[0] for r in runs), key=lambda r: r[0])
        cached = min((r[1] for r in runs), key=lambda r: r[0])
        print(f"baseline (json.load + devkit-style index): {base[0]:6.2f} s  peak {base[1]:6.2f} GiB")
        print(f"laptnet NuScenesDataset, first load:       {ours[0]:6.2f} s  peak {ours[1]:6.2f} GiB")
        print(f"laptnet NuScenesDataset, index cached:     {cached[0]:6.2f} s  peak {cached[1]:6.2f} GiB")
        print(f"ratio baseline/laptnet first load: time {base[0] / ours[0]:.2f}x  memory {base[1] / ours[1]:.2f}x")
        print(f"ratio baseline/laptnet cached:     time {base[0] / cached[0]:.2f}x  memory {base[1] / cached[1]:.2f}x")


if __name__ == "__main__":
    main()
