"""Benchmark: pooled closest-point depth maps per sample (six cameras), against a plain baseline.

Measures only, asserts nothing. The input is a generated nuScenes-like sample: a 32-beam LiDAR
sweep (~34k points, ray-cast onto a ground plane and a wavy wall), the six-camera rig with
nuScenes-like calibrations at 1600 x 900, and the default preprocessing (128 x 352, factor 16).

- ``ours``: laptnet_cli.depth.pooling.depth_maps (one conservative float32 cull product for all
  cameras, the float64 reference's operations on the survivors of all cameras at once, segment-min
  at the pooled size).
- ``old path``: the same pooling after the plain float64 reference projection of every point into
  every camera (``project=project_points``).
- ``baseline``: per camera: transform, project, then a Python loop writing the closest point of
  each pixel into a full-size depth image, then a min-pool (the paper's definition, written plainly).
- ``lexsort``: our projection with a sort-based segment-min instead of ``np.minimum.at``.

``--cloud nulike`` (the default) takes its sweeps from bench/nuscenes_like.py instead (HDL-32E
interleaved laser order, walls and boxes, ~34.5k points of which ~23k land in the images);
``--cloud rings`` is the ground-and-wall sweep above, ring by ring.

Usage: ``python bench/bench_depth.py [--samples 20] [--nsweeps 1] [--downsample 16 ...] [--cloud nulike|rings]``
and optionally ``--dataroot D --version V`` to time the whole command end to end on a dataset
(shards, LiDAR reading and all; one worker).
"""

from __future__ import annotations

import argparse
import math
import tempfile
import time

import numpy as np

from laptnet_cli.depth.blas import use_single_blas_thread
from laptnet_cli.depth.pooling import Projected, depth_maps, pool_min_depth, project_points, project_points_fast
from laptnet_cli.geometry import compose, invert_transform, quaternion_from_yaw, rigid_transform
from laptnet_cli.preprocessing import ImagePreprocessing

CAM_YAWS = (55, 0, -55, 110, 180, -110)  # CAMERA_CHANNELS order
CAM_BASE = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])  # cam x->ego -y, y->-z, z->+x


def lidar_sweep(rng, beams=32, azimuths=1085):
    """A ring-structured sweep in the LiDAR frame: returns on the ground or on a wavy wall."""
    elev = np.radians(np.linspace(-30.67, 10.67, beams))[:, None]
    az = np.linspace(0, 2 * np.pi, azimuths, endpoint=False)[None, :] + rng.uniform(0, 0.005)
    dirs = np.stack(np.broadcast_arrays(np.cos(elev) * np.cos(az), np.cos(elev) * np.sin(az), np.sin(elev)), -1)
    dirs = dirs.reshape(-1, 3)
    wall_r = 12 + 8 * np.sin(3 * np.arctan2(dirs[:, 1], dirs[:, 0])) ** 2
    t_wall = wall_r / np.hypot(dirs[:, 0], dirs[:, 1])
    with np.errstate(divide="ignore"):
        t_ground = np.where(dirs[:, 2] < 0, -1.84 / dirs[:, 2], np.inf)
    t = np.minimum(t_wall, t_ground) * rng.uniform(0.995, 1.005, len(dirs))
    keep = t < 70
    pts = dirs[keep] * t[keep, None]
    rings = np.repeat(np.arange(beams), azimuths)[keep]
    return np.column_stack([pts, rng.uniform(0, 255, len(pts)), rings]).astype(np.float32)


def rig(prep):
    """cam_from_global (6, 4, 4), K' (6, 3, 3), global_from_lidar for a pose far from the origin."""
    global_from_ego_lidar = rigid_transform(quaternion_from_yaw(0.7), [1234.5, 987.6, 0.0])
    global_from_ego_cam = rigid_transform(quaternion_from_yaw(0.702), [1234.7, 987.8, 0.0])  # 30 ms later
    ego_from_lidar = rigid_transform(quaternion_from_yaw(-np.pi / 2), [0.94, 0.0, 1.84])
    mats, Ks = [], []
    for yaw in CAM_YAWS:
        rot = rigid_transform(quaternion_from_yaw(math.radians(yaw)), [0, 0, 0])[:3, :3] @ CAM_BASE
        ego_from_cam = rigid_transform(rot, [1.2 * math.cos(math.radians(yaw)) + 0.5, 0.0, 1.55])
        mats.append(invert_transform(ego_from_cam) @ invert_transform(global_from_ego_cam))
        f = 809.2 if yaw == 180 else 1266.4
        Ks.append(prep.intrinsics([[f, 0, 816.3], [0, f, 491.5], [0, 0, 1]]))
    return np.stack(mats), np.stack(Ks), compose(global_from_ego_lidar, ego_from_lidar)


def baseline(sweeps, cam_from_global, Ks, final_dim, factors, min_depth=1.0):
    """Per camera: transform, project, full-size closest-point image by a Python loop, min-pool."""
    f_h, f_w = final_dim
    out = {d: [] for d in factors}
    counts = []
    for c in range(len(cam_from_global)):
        image = np.full((f_h, f_w), np.inf)
        count = 0
        for points, global_from_lidar in sweeps:
            mat = cam_from_global[c] @ global_from_lidar
            cam = points[:, :3].astype(np.float64) @ mat[:3, :3].T + mat[:3, 3]
            z = cam[:, 2]
            with np.errstate(divide="ignore", invalid="ignore"):
                u = Ks[c, 0, 0] * cam[:, 0] / z + Ks[c, 0, 1] * cam[:, 1] / z + Ks[c, 0, 2]
                v = Ks[c, 1, 0] * cam[:, 0] / z + Ks[c, 1, 1] * cam[:, 1] / z + Ks[c, 1, 2]
            for uu, vv, zz in zip(u.tolist(), v.tolist(), z.tolist(), strict=True):
                if zz > min_depth and 0 <= uu < f_w and 0 <= vv < f_h:
                    r, col = int(math.floor(vv)), int(math.floor(uu))
                    count += 1
                    if zz < image[r, col]:
                        image[r, col] = zz
        counts.append(count)
        for d in factors:
            pooled = image.reshape(f_h // d, d, f_w // d, d).min(axis=(1, 3))
            pooled[np.isinf(pooled)] = 0
            out[d].append(pooled.astype(np.float16))
    return {d: np.stack(v) for d, v in out.items()}, np.array(counts)


def lexsort_variant(sweeps, cam_from_global, Ks, final_dim, factors, min_depth=1.0):
    proj = Projected.concatenate(
        project_points(p, cam_from_global @ g, Ks, final_dim, min_depth) for p, g in sweeps
    )
    n_cams, (f_h, f_w) = len(cam_from_global), final_dim
    out = {}
    for d in factors:
        h_d, w_d = f_h // d, f_w // d
        key = (proj.cam * h_d + proj.row // d) * w_d + proj.col // d
        order = np.lexsort((proj.z, key))
        k = key[order]
        first = np.ones(len(k), bool)
        first[1:] = k[1:] != k[:-1]
        flat = np.zeros(n_cams * h_d * w_d)
        flat[k[first]] = proj.z[order][first]
        out[d] = flat.reshape(n_cams, h_d, w_d).astype(np.float16)
    return out


def timed(fn, inputs, repeat=1):
    best = math.inf
    for _ in range(repeat):
        start = time.perf_counter()
        results = [fn(*args) for args in inputs]
        best = min(best, time.perf_counter() - start)
    return best, results


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--samples", type=int, default=20, help="generated samples for the core timing")
    parser.add_argument("--baseline-samples", type=int, default=3, help="samples for the (slow) baseline")
    parser.add_argument("--nsweeps", type=int, default=1, help="LiDAR sweeps per sample")
    parser.add_argument("--downsample", type=int, action="append", help="factor(s); default 16")
    parser.add_argument("--dataroot", help="also time the whole command on this dataset")
    parser.add_argument("--version", default="v1.0-mini")
    parser.add_argument("--cloud", choices=("nulike", "rings"), default="nulike", help="generated sweeps")
    args = parser.parse_args()
    factors = tuple(args.downsample or [16])
    prep = ImagePreprocessing.lss_eval((1600, 900))
    cam_from_global, Ks, global_from_lidar = rig(prep)
    rng = np.random.default_rng(0)
    if args.cloud == "nulike":
        import sys
        from pathlib import Path

        sys.path.insert(0, str(Path(__file__).resolve().parent))
        from nuscenes_like import lidar_points

        sweep = lidar_points
    else:
        sweep = lidar_sweep
    samples = [[(sweep(rng), global_from_lidar) for _ in range(args.nsweeps)] for _ in range(args.samples)]
    n_points = np.mean([sum(len(p) for p, _ in s) for s in samples])
    print(f"input: {args.samples} samples x {args.nsweeps} sweep(s), {n_points:.0f} points/sample, six cameras, "
          f"final {prep.final_dim[0]}x{prep.final_dim[1]}, factors {list(factors)}")

    inputs = [(s, cam_from_global, Ks, prep.final_dim, factors) for s in samples]
    use_single_blas_thread()  # as precompute-depth runs (laptnet_cli.depth.blas), for the whole bench
    t_ours, ours = timed(depth_maps, inputs, repeat=3)
    t_old, old = timed(lambda *a: depth_maps(*a, project=project_points), inputs, repeat=3)
    t_lex, lex = timed(lexsort_variant, inputs, repeat=3)
    nb = min(args.baseline_samples, args.samples)
    t_base, base = timed(baseline, inputs[:nb])
    same = all(np.array_equal(ours[i][0][d], base[i][0][d]) and np.array_equal(ours[i][1], base[i][1])
               for i in range(nb) for d in factors)
    same_lex = all(np.array_equal(ours[i][0][d], lex[i][d]) for i in range(args.samples) for d in factors)
    same_old = all(ours[i][0][d].tobytes() == old[i][0][d].tobytes() and np.array_equal(ours[i][1], old[i][1])
                   for i in range(args.samples) for d in factors)
    r_ours, r_lex, r_base = args.samples / t_ours, args.samples / t_lex, nb / t_base
    r_old = args.samples / t_old
    print(f"ours (np.minimum.at)  {r_ours:9.1f} samples/s  ({1e3 / r_ours:7.2f} ms/sample)")
    print(f"old path (plain f64)  {r_old:9.1f} samples/s  ({1e3 / r_old:7.2f} ms/sample)")
    print(f"new (culled) vs old path: {r_ours / r_old:.2f}x; maps identical: {same_old}")
    print(f"ours with lexsort     {r_lex:9.1f} samples/s  ({1e3 / r_lex:7.2f} ms/sample)")
    print("baseline (per camera, Python closest-point loop, full-size image, min-pool)")
    print(f"                      {r_base:9.2f} samples/s  ({1e3 / r_base:7.1f} ms/sample)")
    print(f"speed-up vs baseline: {r_ours / r_base:.0f}x; minimum.at vs lexsort: {r_ours / r_lex:.1f}x")
    print(f"maps identical to the baseline: {same}; to the lexsort variant: {same_lex}")
    coverage = np.mean([(o[0][factors[0]] > 0).mean() for o in ours])
    print(f"cells with a depth at d={factors[0]}: {100 * coverage:.1f} %")

    # Split of our time: projection vs pooling.
    t_proj, projs = timed(lambda s, m, k, f, fs: Projected.concatenate(project_points_fast(p, m @ g, k, f)
                                                                       for p, g in s),
                          inputs, repeat=3)
    t_pool, _ = timed(lambda p: pool_min_depth(p, 6, prep.final_dim, factors), [(p,) for p in projs], repeat=3)
    print(f"of which projection (culled) {1e3 * t_proj / args.samples:.2f} ms, "
          f"pooling {1e3 * t_pool / args.samples:.2f} ms "
          "per sample")

    if args.dataroot:
        from laptnet_cli.depth import LidarSettings
        from laptnet_cli.depth.stage import precompute_depth

        with tempfile.TemporaryDirectory() as tmp:
            s = precompute_depth(args.dataroot, args.version, f"{tmp}/out", factors=factors,
                                 lidar=LidarSettings(args.nsweeps), workers=1, progress=False)
        print(f"end to end on {args.dataroot} ({args.version}): {s['samples']} samples in {s['seconds']:.2f} s "
              f"= {s['samples_per_second']:.1f} samples/s (one worker, dataset loading included)")


if __name__ == "__main__":
    main()
