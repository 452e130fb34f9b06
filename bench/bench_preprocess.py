"""Benchmark: the two preprocessing commands end to end against the field's usual path, in one run.

Measures only, asserts nothing. On several nuScenes-format datasets, one core:

- ``synth``: a generated ``laptnet synth`` dataset of ``--scenes x --samples-per-scene`` samples at
  1600 x 900 with ~29.5k LiDAR points per sweep (beams in elevation order), only key-frame
  camera readings in its tables and one calibration per scene (depth and GT);
- ``nulike``: bench/nuscenes_like.py's nuScenes-like data (depth only: it has no map expansion),
  at two sizes, ``--nulike-scenes A,B`` scenes of 40 samples (default 6,18: 240 and 720 samples):
  ~34.7k points per sweep in the HDL-32E's interleaved laser order, ~20k of them in the images,
  77 sample_data and ego_pose records per sample (LiDAR, camera and radar sweeps), 12
  calibrated_sensor records per scene. The two sizes give the marginal cost per sample
  (difference of the whole command's wall time over the difference in samples), which is what
  the issue-24 measurement on an unseen 720-sample dataset reported;
- ``--dataroot D --version V``: an existing dataset instead.

What is timed:

- ``precompute-depth`` and ``gen-gt`` (exact rule, the default): the whole command (tables, shards,
  checksums, manifest; ``--workers 1`` unless asked) in a fresh process, per sample by the command's
  own rate (samples over the time from the first sample to the last shard written: dataset loading
  and start-up drop out). With ``--before DIR`` an older checkout's commands are timed too, in the
  same run. Every timing is repeated ``--repeat`` times, interleaved, and the fastest kept.
- the field's path, per sample over the second half of the samples (the first half warms up;
  at most ``--field-samples`` samples):
  - depth: per camera, the nuScenes devkit's ``map_pointcloud_to_image`` steps without the image
    (``LidarPointCloud.from_file``, the four pyquaternion rotate/translate steps, ``view_points``
    with the preprocessed K', the depth/FOV mask), a full-size closest-point image by
    ``np.minimum.at`` and a min-pool of kernel d;
  - GT: the devkit's ``NuScenesMap.get_map_mask`` for the map layers and, per box,
    ``Box`` + pyquaternion + ``cv2.fillPoly`` (Lift-Splat-Shoot's ``get_binimg``).
- the field's path runs on one BLAS thread (``laptnet_cli.depth.blas``), as our projection does:
  numpy's default, a thread per core, spins on a shared 2-core machine (measured 3x slower
  there); it is timed so too, once, at the end;
- with ``--cold``, nulike once more with its LiDAR files dropped from the page cache before each
  timing (``posix_fadvise(DONTNEED)``): a dataset read for the first time, as an unseen one is;
- the ratios field / ours; last, the field's path once more with the glibc malloc settings our
  commands use (``laptnet_cli.runtime.keep_freed_memory``), a like-for-like figure.

The devkit (``pip install --no-deps nuscenes-devkit==1.2.0`` plus the test extra) must be installed.
Usage: ``python bench/bench_preprocess.py [--datasets synth,nulike] [--scenes 10 --samples-per-scene 24]``
``[--nulike-scenes 6,18] [--cold] [--dataroot D --version V] [--only depth|gt] [--repeat 3] [--before DIR]``
``[--workers 1]``.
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
from laptnet_cli.depth.blas import single_blas_thread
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


def command_run(kind: str, dataroot, version: str, tree, workers: int) -> dict:
    """One run of the whole command in a fresh process running the code of ``tree`` (None: this
    checkout): ``{"rate", "seconds", "computed"}`` as the command reports them."""
    env = dict(os.environ)
    if tree is not None:
        env["PYTHONPATH"] = str(Path(tree).resolve())
    out = subprocess.run([sys.executable, "-c", _RUN, kind, str(dataroot), version, str(workers)], env=env,
                         capture_output=True, text=True, check=True, cwd=tree or None)
    return json.loads(out.stdout.strip().splitlines()[-1])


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


def evict_lidar(dataroot) -> None:
    """Drop the dataset's LiDAR files from the page cache (``posix_fadvise(DONTNEED)``; no root
    needed): the next reads come from the disk, as on a dataset read for the first time."""
    for path in Path(dataroot).glob("*/LIDAR_TOP/*.pcd.bin"):
        fd = os.open(path, os.O_RDONLY)
        try:
            os.posix_fadvise(fd, 0, 0, os.POSIX_FADV_DONTNEED)
        finally:
            os.close(fd)


def time_dataset(name, dataroot, version, kinds, trees, args, sizes=None, cold=False) -> dict:
    """Time ``kinds`` on one dataset (and, with ``sizes``: {version: samples}, the marginal cost per
    sample between its smallest and largest version; with ``cold``, the LiDAR files evicted from
    the page cache before each timing). Prints one line per kind; returns {label: (field, ours
    ms, tokens)}."""
    from nuscenes.nuscenes import NuScenes

    from laptnet_cli.nuscenes import NuScenesDataset

    ds = NuScenesDataset(dataroot, version)
    tokens = [s.token for s in ds.samples()]
    n = len(tokens)
    nusc = NuScenes(version, str(dataroot), verbose=False)
    points = np.mean([os.path.getsize(Path(dataroot) / ds.channel_data(t, "LIDAR_TOP").filename) / 20 for t in tokens])
    tables = {t: len(json.loads((Path(dataroot) / version / f"{t}.json").read_text()))
              for t in ("scene", "sample_data", "ego_pose", "calibrated_sensor")}
    name = f"{name}, cold" if cold else name
    print(f"[{name}] {dataroot} {version}: {n} samples, {points:.0f} LiDAR points per sweep, "
          f"{np.mean([len(ds.annotations(t)) for t in tokens]):.1f} boxes per sample, tables {tables}; one core")
    field_tokens = tokens[: args.field_samples]
    results = {}
    for kind, label in (("depth", "precompute-depth"), ("gt", "gen-gt")):
        if kind not in kinds or args.only not in (None, kind):
            continue
        if kind == "depth":
            cam0 = ds.channel_data(tokens[0], CAMERA_CHANNELS[0])
            prep = ImagePreprocessing.lss_eval((cam0.width, cam0.height))
            field = functools.partial(field_depth, nusc, prep, 16)
        else:
            field = functools.partial(field_gt, nusc, {}, DEFAULT_CLASSES, GridConfig())
            field(tokens[0])  # loads the map APIs (not timed)
        versions = sizes or {version: n}
        best = {(tree_name, v): {"ms": np.inf, "seconds": np.inf} for tree_name, _ in trees for v in versions}
        best_field = np.inf
        for _ in range(args.repeat):  # interleaved, so that a slow spell of a shared machine hits all alike
            if cold:
                evict_lidar(dataroot)
            with single_blas_thread():
                best_field = min(best_field, field_marginal(field, field_tokens, 1))
            for tree_name, tree in trees:
                for v in versions:
                    if cold:
                        evict_lidar(dataroot)
                    r = command_run(kind, dataroot, v, tree, args.workers)
                    b = best[(tree_name, v)]
                    b["ms"] = min(b["ms"], 1e3 / r["rate"])
                    b["seconds"] = min(b["seconds"], r["seconds"])
        line = f"[{name}] {label:17s} field's path {best_field:6.2f} ms/sample"
        ours = {}
        for tree_name, _ in trees:
            ms = best[(tree_name, version)]["ms"]
            ours[tree_name] = ms
            line += f" | {tree_name} {ms:5.2f} ms/sample ({best_field / ms:5.1f}x)"
            if sizes and len(versions) > 1:
                (v_small, n_small), (v_big, n_big) = min(versions.items(), key=lambda kv: kv[1]), \
                    max(versions.items(), key=lambda kv: kv[1])
                marginal = 1e3 * (best[(tree_name, v_big)]["seconds"] - best[(tree_name, v_small)]["seconds"]) / (
                    n_big - n_small)
                line += f", marginal {marginal:5.2f} ms/sample {n_small}->{n_big} ({best_field / marginal:5.1f}x)"
        if args.before:
            line += f" | now / before: {ours['before'] / ours['now']:.2f}x faster"
        print(line, flush=True)
        if not cold:
            results[label] = (field, ours["now"], field_tokens)
    return results


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--datasets", default="synth,nulike", help="comma-separated: synth, nulike")
    parser.add_argument("--dataroot", help="An existing dataset (instead of --datasets)")
    parser.add_argument("--version", default="v1.0-synth")
    parser.add_argument("--scenes", type=int, default=10, help="scenes of the generated synth dataset")
    parser.add_argument("--samples-per-scene", type=int, default=24, help="samples per generated synth scene")
    parser.add_argument("--synth-root", help="an already generated synth dataset to use for 'synth' (generating "
                                             "240 samples takes minutes)")
    parser.add_argument("--nulike-scenes", default="6,18", help="scenes (of 40 samples) of the nuScenes-like "
                                                                "dataset's two sizes")
    parser.add_argument("--field-samples", type=int, default=240, help="samples the field's path runs on")
    parser.add_argument("--only", choices=("depth", "gt"), help="time one command only")
    parser.add_argument("--cold", action="store_true", help="nulike also with its LiDAR files evicted from the page "
                                                            "cache before each timing (a dataset read the first time)")
    parser.add_argument("--repeat", type=int, default=3, help="runs of each timing; the fastest is kept")
    parser.add_argument("--before", help="an older checkout (e.g. git worktree add /tmp/before <commit>): its "
                                         "commands are timed in the same run, interleaved with this one's")
    parser.add_argument("--workers", type=int, default=1, help="--workers of the timed commands (the field's "
                                                               "path runs on one core)")
    args = parser.parse_args()

    from laptnet_cli import runtime

    tmp_dir = tempfile.TemporaryDirectory(prefix="bench_preprocess_")
    tmp = Path(tmp_dir.name)
    os.environ.setdefault("LAPTNET_CACHE_DIR", str(tmp / "cache"))
    trees = [("before", args.before)] if args.before else []
    trees.append(("now", None))
    timed = {}
    if args.dataroot:
        timed.update(time_dataset("given", Path(args.dataroot), args.version, ("depth", "gt"), trees, args))
    for name in ([] if args.dataroot else args.datasets.split(",")):
        if name == "synth" and args.synth_root:
            dataroot = Path(args.synth_root)
            res = time_dataset("synth", dataroot, args.version, ("depth", "gt"), trees, args)
        elif name == "synth":
            from laptnet_cli.synth import generate_dataset

            dataroot = tmp / "synth"
            t = time.perf_counter()
            generate_dataset(dataroot, version=args.version, scenes=args.scenes,
                             samples_per_scene=args.samples_per_scene, render_scale=0.25, progress=False)
            print(f"generated a synthetic dataset ({args.scenes} x {args.samples_per_scene} samples) "
                  f"in {time.perf_counter() - t:.1f} s")
            res = time_dataset("synth", dataroot, args.version, ("depth", "gt"), trees, args)
        elif name == "nulike":
            sys.path.insert(0, str(Path(__file__).resolve().parent))
            from nuscenes_like import generate

            dataroot = tmp / "nulike"
            counts = sorted(int(v) for v in args.nulike_scenes.split(","))
            t = time.perf_counter()
            sizes = generate(dataroot, max(counts), versions=counts, progress=False)
            print(f"generated a nuScenes-like dataset ({sizes}) in {time.perf_counter() - t:.1f} s")
            largest = max(sizes, key=sizes.get)
            res = time_dataset("nulike", dataroot, largest, ("depth",), trees, args, sizes=sizes)
            if args.cold:
                time_dataset("nulike", dataroot, largest, ("depth",), trees, args, sizes=sizes, cold=True)
        else:
            raise SystemExit(f"--datasets: unknown dataset {name!r} (synth, nulike)")
        timed.update({f"[{name}] {label}": v for label, v in res.items()})
    # Our commands set glibc's malloc thresholds (laptnet_cli.runtime.keep_freed_memory); the field's
    # path above ran with the defaults, as its tools do. The same settings here, for a like-for-like
    # figure (last: they cannot be undone in this process).
    # The field's path above ran on one BLAS thread, as our commands do (laptnet_cli.depth.blas);
    # numpy's default (a thread per core) spins on a shared machine: the same path once more so.
    for label, (field, ours, tokens) in timed.items():
        default = min(field_marginal(field, tokens, 1) for _ in range(args.repeat))
        print(f"{label:26s} field's path, default BLAS threads {default:6.2f} ms/sample ({default / ours:5.1f}x)")
    if runtime.keep_freed_memory():
        for label, (field, ours, tokens) in timed.items():
            with single_blas_thread():
                tuned = min(field_marginal(field, tokens, 1) for _ in range(args.repeat))
            print(f"{label:26s} field's path, our malloc settings {tuned:6.2f} ms/sample ({tuned / ours:5.1f}x)")
    tmp_dir.cleanup()


if __name__ == "__main__":
    main()
