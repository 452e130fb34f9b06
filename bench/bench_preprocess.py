"""Benchmark: the two preprocessing commands end to end against the field's usual path, in one run.

Measures only, asserts nothing. On a nuScenes-format dataset (default: a generated synthetic one of
``--scenes x --samples-per-scene`` samples at 1600 x 900 with ~30k LiDAR points per sweep), one core:

- ``precompute-depth`` and ``gen-gt`` (exact rule, the default): the whole command (tables, shards,
  checksums, manifest; ``--workers 1`` unless asked) in a fresh process, per sample by the command's
  own rate (samples over the time from the first sample to the last shard written: dataset loading
  and start-up drop out). With ``--before DIR`` an older checkout's commands are timed too, in the
  same run. Every timing is repeated ``--repeat`` times, interleaved, and the fastest kept.
- the field's path, per sample over the second half of the samples (the first half warms up):
  - depth: per camera, the nuScenes devkit's ``map_pointcloud_to_image`` steps without the image
    (``LidarPointCloud.from_file``, the four pyquaternion rotate/translate steps, ``view_points``
    with the preprocessed K', the depth/FOV mask), a full-size closest-point image by
    ``np.minimum.at`` and a min-pool of kernel d;
  - GT: the devkit's ``NuScenesMap.get_map_mask`` for the map layers and, per box,
    ``Box`` + pyquaternion + ``cv2.fillPoly`` (Lift-Splat-Shoot's ``get_binimg``).
- the ratios field / ours; last, the field's path once more with the glibc malloc settings our
  commands use (``laptnet_cli.runtime.keep_freed_memory``), a like-for-like figure.

The devkit (``pip install --no-deps nuscenes-devkit==1.2.0`` plus the test extra) must be installed.
Usage: ``python bench/bench_preprocess.py [--scenes 10 --samples-per-scene 24] [--dataroot D --version V]``
``[--only depth|gt] [--repeat 3] [--before DIR] [--workers 1]``.
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from laptnet_cli.conventions import CAMERA_CHANNELS, DEFAULT_CLASSES, GridConfig
from laptnet_cli.preprocessing import ImagePreprocessing


def field_depth(nusc, prep: ImagePreprocessing, factor: int, sample_token: str) -> np.ndarray:
    """(6, fH/d, fW/d) float16 pooled depth of one sample, the devkit's way, camera by camera."""
    from nuscenes.utils.data_classes import LidarPointCloud
    from nuscenes.utils.geometry_utils import view_points
    from pyquaternion import Quaternion

    rec = nusc.get("sample", sample_token)
    lidar_sd = nusc.get("sample_data", rec["data"]["LIDAR_TOP"])
    f_h, f_w = prep.final_dim
    out = []
    for channel in CAMERA_CHANNELS:
        cam_sd = nusc.get("sample_data", rec["data"][channel])
        pc = LidarPointCloud.from_file(str(Path(nusc.dataroot) / lidar_sd["filename"]))
        cs = nusc.get("calibrated_sensor", lidar_sd["calibrated_sensor_token"])
        pc.rotate(Quaternion(cs["rotation"]).rotation_matrix)
        pc.translate(np.array(cs["translation"]))
        pose = nusc.get("ego_pose", lidar_sd["ego_pose_token"])
        pc.rotate(Quaternion(pose["rotation"]).rotation_matrix)
        pc.translate(np.array(pose["translation"]))
        pose = nusc.get("ego_pose", cam_sd["ego_pose_token"])
        pc.translate(-np.array(pose["translation"]))
        pc.rotate(Quaternion(pose["rotation"]).rotation_matrix.T)
        cs = nusc.get("calibrated_sensor", cam_sd["calibrated_sensor_token"])
        pc.translate(-np.array(cs["translation"]))
        pc.rotate(Quaternion(cs["rotation"]).rotation_matrix.T)
        depths = pc.points[2, :]
        uv = view_points(pc.points[:3, :], prep.intrinsics(cs["camera_intrinsic"]), normalize=True)
        mask = (depths > 1.0) & (uv[0] >= 0) & (uv[0] < f_w) & (uv[1] >= 0) & (uv[1] < f_h)
        image = np.full((f_h, f_w), np.inf)
        np.minimum.at(image, (uv[1, mask].astype(int), uv[0, mask].astype(int)), depths[mask])
        pooled = image.reshape(f_h // factor, factor, f_w // factor, factor).min(axis=(1, 3))
        pooled[np.isinf(pooled)] = 0
        out.append(pooled.astype(np.float16))
    return np.stack(out)


def field_gt(nusc, maps: dict, classes, grid: GridConfig, sample_token: str) -> dict:
    """Every class of one sample, the field's way: tests/test_gt_field.py's devkit oracle (boxes by
    ``cv2.fillPoly`` as LSS's get_binimg, map layers by ``NuScenesMap.get_map_mask``)."""
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
    from test_gt_field import devkit_field_grids

    return devkit_field_grids(nusc, maps, sample_token, classes, grid)


_RUN = """
import json, os, sys, tempfile
from laptnet_cli.depth.stage import precompute_depth
from laptnet_cli.gt.stage import generate_gt
kind, dataroot, version, workers = sys.argv[1], sys.argv[2], sys.argv[3], int(sys.argv[4])
with tempfile.TemporaryDirectory() as tmp:
    run = precompute_depth if kind == "depth" else generate_gt
    s = run(dataroot, version, tmp + "/out", workers=workers, progress=False)
print(json.dumps({"rate": s["samples_per_second"], "seconds": s["seconds"], "computed": s["computed"]}))
"""


def command_ms(kind: str, dataroot, version: str, tree, workers: int) -> float:
    """ms per sample of the whole command by its own rate (samples computed over the time from the
    first sample to the last shard written: dataset loading and start-up excluded), in a fresh
    process running the code of ``tree`` (None: this checkout)."""
    env = dict(os.environ)
    if tree is not None:
        env["PYTHONPATH"] = str(Path(tree).resolve())
    out = subprocess.run([sys.executable, "-c", _RUN, kind, str(dataroot), version, str(workers)], env=env,
                         capture_output=True, text=True, check=True, cwd=tree or None)
    return 1e3 / json.loads(out.stdout.strip().splitlines()[-1])["rate"]


def field_marginal(fn, tokens, repeat: int) -> float:
    """ms per sample of ``fn(token)`` over the second half of ``tokens`` (the first half warms up)."""
    best = np.inf
    for _ in range(repeat):
        for token in tokens[: len(tokens) // 2]:
            fn(token)
        t = time.perf_counter()
        for token in tokens[len(tokens) // 2:]:
            fn(token)
        best = min(best, time.perf_counter() - t)
    return 1e3 * best / (len(tokens) - len(tokens) // 2)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dataroot", help="An existing dataset (default: generate a synthetic one)")
    parser.add_argument("--version", default="v1.0-synth")
    parser.add_argument("--scenes", type=int, default=10, help="scenes of the generated dataset")
    parser.add_argument("--samples-per-scene", type=int, default=24, help="samples per generated scene")
    parser.add_argument("--only", choices=("depth", "gt"), help="time one command only")
    parser.add_argument("--repeat", type=int, default=3, help="runs of each timing; the fastest is kept")
    parser.add_argument("--before", help="an older checkout (e.g. git worktree add /tmp/before <commit>): its "
                                         "commands are timed in the same run, interleaved with this one's")
    parser.add_argument("--workers", type=int, default=1, help="--workers of the timed commands (the field's "
                                                               "path runs on one core)")
    args = parser.parse_args()

    from nuscenes.nuscenes import NuScenes

    from laptnet_cli import runtime
    from laptnet_cli.nuscenes import NuScenesDataset

    tmp_dir = tempfile.TemporaryDirectory(prefix="bench_preprocess_")
    tmp = Path(tmp_dir.name)
    os.environ.setdefault("LAPTNET_CACHE_DIR", str(tmp / "cache"))
    if args.dataroot:
        dataroot = Path(args.dataroot)
    else:
        from laptnet_cli.synth import generate_dataset

        dataroot = tmp / "synth"
        t = time.perf_counter()
        generate_dataset(dataroot, version=args.version, scenes=args.scenes, samples_per_scene=args.samples_per_scene,
                         render_scale=0.25, progress=False)
        print(f"generated a synthetic dataset ({args.scenes} x {args.samples_per_scene} samples) "
              f"in {time.perf_counter() - t:.1f} s")
    ds = NuScenesDataset(dataroot, args.version)
    samples = ds.samples()
    tokens = [s.token for s in samples]
    n = len(tokens)
    nusc = NuScenes(args.version, str(dataroot), verbose=False)
    points = np.mean([os.path.getsize(dataroot / ds.channel_data(t, "LIDAR_TOP").filename) / 20 for t in tokens])
    print(f"{n} samples, {points:.0f} LiDAR points per sweep, {np.mean([len(ds.annotations(t)) for t in tokens]):.1f}"
          " boxes per sample; one core")

    trees = [("before", args.before)] if args.before else []
    trees.append(("now", None))
    fields, ours = {}, {}
    for kind, label in (("depth", "precompute-depth"), ("gt", "gen-gt")):
        if args.only not in (None, kind):
            continue
        if kind == "depth":
            cam0 = ds.channel_data(tokens[0], CAMERA_CHANNELS[0])
            prep = ImagePreprocessing.lss_eval((cam0.width, cam0.height))
            field = functools.partial(field_depth, nusc, prep, 16)
        else:
            field = functools.partial(field_gt, nusc, {}, DEFAULT_CLASSES, GridConfig())
            field(tokens[0])  # loads the map APIs (not timed)
        best = {name: np.inf for name, _ in trees}
        best_field = np.inf
        for _ in range(args.repeat):  # interleaved, so that a slow spell of a shared machine hits all alike
            best_field = min(best_field, field_marginal(field, tokens, 1))
            for name, tree in trees:
                best[name] = min(best[name], command_ms(kind, dataroot, args.version, tree, args.workers))
        line = f"{label:17s} field's path {best_field:6.2f} ms/sample"
        for name, _ in trees:
            line += f" | {name} {best[name]:5.2f} ms/sample ({best_field / best[name]:5.1f}x)"
        if args.before:
            line += f" | now / before: {best['before'] / best['now']:.2f}x faster"
        print(line)
        fields[label], ours[label] = field, best["now"]
    # Our commands set glibc's malloc thresholds (laptnet_cli.runtime.keep_freed_memory); the field's
    # path above ran with the defaults, as its tools do. The same settings here, for a like-for-like
    # figure (last: they cannot be undone in this process).
    if runtime.keep_freed_memory():
        for label, field in fields.items():
            tuned = min(field_marginal(field, tokens, 1) for _ in range(args.repeat))
            print(f"{label:17s} field's path, our malloc settings {tuned:6.2f} ms/sample ({tuned / ours[label]:5.1f}x)")
    tmp_dir.cleanup()


if __name__ == "__main__":
    main()
