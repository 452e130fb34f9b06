"""Benchmark: the two preprocessing commands end to end against the field's usual path, in one run.

Measures only, asserts nothing. On a nuScenes-format dataset (default: a generated synthetic one of
``--scenes x --samples-per-scene`` samples at 1600 x 900 with ~30k LiDAR points per sweep), one core:

- ``precompute-depth`` and ``gen-gt`` (exact rule, the default): the whole command (tables, workers=1,
  shards, checksums, manifest) on the first half of the shards and on all of them; the *marginal
  cost per sample* is ``(t_all - t_half) / (n - n_half)``, so dataset loading and other one-off
  costs drop out. Each is run ``--repeat`` times, alternating, and the fastest is kept.
- the field's path, per sample, timed the same way over the same samples:
  - depth: per camera, the nuScenes devkit's ``map_pointcloud_to_image`` steps without the image
    (``LidarPointCloud.from_file``, the four pyquaternion rotate/translate steps, ``view_points``
    with the preprocessed K', the depth/FOV mask), a full-size closest-point image by
    ``np.minimum.at`` and a min-pool of kernel d;
  - GT: the devkit's ``NuScenesMap.get_map_mask`` for the map layers and, per box,
    ``Box`` + pyquaternion + ``cv2.fillPoly`` (Lift-Splat-Shoot's ``get_binimg``).
- the ratios field / ours.

The devkit (``pip install --no-deps nuscenes-devkit==1.2.0`` plus the test extra) must be installed.
Usage: ``python bench/bench_preprocess.py [--scenes 10 --samples-per-scene 24] [--dataroot D --version V]``
``[--only depth|gt] [--repeat 2]``.
"""

from __future__ import annotations

import argparse
import os
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

from laptnet_cli.conventions import BOX_CLASSES, CAMERA_CHANNELS, DEFAULT_CLASSES, GridConfig
from laptnet_cli.preprocessing import ImagePreprocessing


def field_depth(nusc, sample_token: str, prep: ImagePreprocessing, factor: int) -> np.ndarray:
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


def field_gt(nusc, maps: dict, sample_token: str, classes, grid: GridConfig) -> dict:
    """Every class of one sample: boxes by cv2.fillPoly (LSS get_binimg), map layers by get_map_mask."""
    import cv2
    from nuscenes.eval.common.utils import quaternion_yaw
    from nuscenes.map_expansion.map_api import NuScenesMap
    from nuscenes.utils.data_classes import Box
    from pyquaternion import Quaternion

    rec = nusc.get("sample", sample_token)
    pose = nusc.get("ego_pose", nusc.get("sample_data", rec["data"]["LIDAR_TOP"])["ego_pose_token"])
    (xmin, xmax, dx), (ymin, ymax, dy) = grid.xbound, grid.ybound
    out = {}
    for name in classes:
        if name in BOX_CLASSES:
            img = np.zeros((grid.H, grid.W), dtype=np.uint8)
            for token in rec["anns"]:
                ann = nusc.get("sample_annotation", token)
                if not ann["category_name"].startswith(BOX_CLASSES[name]):
                    continue
                box = Box(ann["translation"], ann["size"], Quaternion(ann["rotation"]))
                box.translate(-np.array(pose["translation"]))
                box.rotate(Quaternion(pose["rotation"]).inverse)
                pts = np.round((box.bottom_corners()[:2].T - [xmin, ymin]) / [dx, dy]).astype(np.int32)
                pts[:, [1, 0]] = pts[:, [0, 1]]
                cv2.fillPoly(img, [pts], 1)
            out[name] = img.astype(bool)
        else:
            location = nusc.get("log", nusc.get("scene", rec["scene_token"])["log_token"])["location"]
            if location not in maps:
                maps[location] = NuScenesMap(str(nusc.dataroot), location)
            yaw = quaternion_yaw(Quaternion(pose["rotation"]))
            patch = (pose["translation"][0], pose["translation"][1], xmax - xmin, ymax - ymin)
            mask = maps[location].get_map_mask(patch, yaw / np.pi * 180 - 90, [name], (grid.H, grid.W))
            out[name] = np.flip(mask, axis=-1)[0].astype(bool)
    return out


def command_seconds(kind: str, dataroot, version: str, out: Path, shard_size: int, num_shards: int) -> tuple:
    """Wall seconds of the whole command (in this process, one worker) on shard 0 of ``num_shards``."""
    from laptnet_cli.depth.stage import precompute_depth
    from laptnet_cli.gt.stage import generate_gt

    shutil.rmtree(out, ignore_errors=True)
    run = precompute_depth if kind == "depth" else generate_gt
    t = time.perf_counter()
    summary = run(dataroot, version, out, workers=1, shard_size=shard_size, shard_index=0, num_shards=num_shards,
                  progress=False)
    return time.perf_counter() - t, summary["computed"]


def marginal(kind: str, dataroot, version: str, tmp: Path, n: int, repeat: int) -> tuple:
    """(ms per sample between half and all samples, samples/s of the full run by its own summary)."""
    half = n // 2
    best_half, best_all = np.inf, np.inf
    for k in range(repeat):
        t_half, c_half = command_seconds(kind, dataroot, version, tmp / f"{kind}-half-{k}", half, 2)
        t_all, c_all = command_seconds(kind, dataroot, version, tmp / f"{kind}-all-{k}", n, 1)
        best_half, best_all = min(best_half, t_half), min(best_all, t_all)
    return 1e3 * (best_all - best_half) / (c_all - c_half), best_half, best_all, c_half, c_all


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
    parser.add_argument("--repeat", type=int, default=2, help="runs of each timing; the fastest is kept")
    args = parser.parse_args()

    from nuscenes.nuscenes import NuScenes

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

    rows = []
    if args.only in (None, "depth"):
        cam0 = ds.channel_data(tokens[0], CAMERA_CHANNELS[0])
        prep = ImagePreprocessing.lss_eval((cam0.width, cam0.height))
        ms_field = field_marginal(lambda t: field_depth(nusc, t, prep, 16), tokens, args.repeat)
        ms_ours, t_half, t_all, c_half, c_all = marginal("depth", dataroot, args.version, tmp, n, args.repeat)
        rows.append(("precompute-depth", ms_ours, ms_field, t_half, t_all, c_half, c_all))
    if args.only in (None, "gt"):
        grid, maps = GridConfig(), {}
        field_gt(nusc, maps, tokens[0], DEFAULT_CLASSES, grid)  # loads the map APIs (not timed)
        ms_field = field_marginal(lambda t: field_gt(nusc, maps, t, DEFAULT_CLASSES, grid), tokens, args.repeat)
        ms_ours, t_half, t_all, c_half, c_all = marginal("gt", dataroot, args.version, tmp, n, args.repeat)
        rows.append(("gen-gt", ms_ours, ms_field, t_half, t_all, c_half, c_all))
    for name, ms_ours, ms_field, t_half, t_all, c_half, c_all in rows:
        print(f"{name:17s} ours {ms_ours:6.2f} ms/sample marginal ({c_half} samples {t_half:.2f} s, {c_all} samples "
              f"{t_all:.2f} s whole command)  field's path {ms_field:6.2f} ms/sample  ->  {ms_field / ms_ours:5.1f}x")
    tmp_dir.cleanup()


if __name__ == "__main__":
    main()
