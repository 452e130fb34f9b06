"""Benchmark: BEV sum-pooling forward + backward, index_add_ / scatter_add_ against QuickCumsum.

Measures only, asserts nothing; methods are interleaved, medians (and mins) reported. The points come from the real
lifts on a nuScenes-like rig (six
cameras 60 degrees apart, K' of a 1600 x 900 camera at the default 128 x 352 preprocessing), so
their cells cluster the way real ones do:

- ``laptnet``: batch 4, 6 cameras, 8 x 22 feature cells, 64 channels, 200 x 200 grid; the LiDAR
  lift with 60% of the cells holding a depth: at most one point per feature cell.
- ``lss``: the same with the frustum lift, 41 depth bins (4..45 m) per cell.

QuickCumsum (the LSS paper's pooling, sort included) is the baseline; ratios are its time over
each method's (> 1: faster than QuickCumsum). ``--dtype bfloat16`` times half-precision features
(accumulated in float32, as under autocast).

Usage: ``python bench/bench_bev_pool.py [--repeats 20] [--dtype float32|bfloat16] [--device cpu|cuda]``
"""

from __future__ import annotations

import argparse
import math
import statistics
import time

import torch

from laptnet_cli.model.bev_pool import bev_sum_pool
from laptnet_cli.model.lift import frustum_lift_indices, lidar_lift_indices

CAM_YAWS = (55, 0, -55, 110, 180, -110)
GRID = ((-50.0, 50.0, 0.5), (-50.0, 50.0, 0.5), (-10.0, 10.0))
METHODS = ("cumsum", "index_add", "scatter_add")  # the baseline first


def nuscenes_like_rig(B=4, device="cpu"):
    """inv(K') (B, 6, 3, 3) and grid_from_cam (B, 6, 4, 4) for six cameras around the ego."""
    axes = torch.tensor([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]], dtype=torch.float64)
    poses, inv_k = torch.zeros(B, 6, 4, 4, dtype=torch.float64), torch.zeros(B, 6, 3, 3, dtype=torch.float64)
    for n, yaw in enumerate(CAM_YAWS):
        a = math.radians(yaw)
        rz = torch.tensor(
            [[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]], dtype=torch.float64
        )
        poses[:, n, :3, :3] = rz @ axes
        poses[:, n, :3, 3] = torch.tensor([1.2 * math.cos(a) + 0.5, 0.0, 1.55], dtype=torch.float64)
        poses[:, n, 3, 3] = 1
        f = (809.2 if yaw == 180 else 1266.4) * 0.22
        inv_k[:, n] = torch.linalg.inv(torch.tensor([[f, 0, 176.0], [0, f, 60.0], [0, 0, 1]], dtype=torch.float64))
    return inv_k.float().to(device), poses.float().to(device)


def cases(device):
    inv_k, poses = nuscenes_like_rig(device=device)
    g = torch.Generator().manual_seed(0)
    depth = torch.rand(4, 6, 8, 22, generator=g) * 50 + 1
    depth[torch.rand(depth.shape, generator=g) > 0.6] = 0  # 60% of the cells hold a LiDAR depth
    lidar = lidar_lift_indices(depth.to(device), inv_k, poses, 16, *GRID)
    lss = frustum_lift_indices(inv_k, poses, 16, (8, 22), *GRID)
    return {"laptnet": lidar, "lss": lss}


def one_run(method, values, lift, grad, device):
    """ms of one forward + backward."""
    x = values.detach().requires_grad_(True)
    if device == "cuda":
        torch.cuda.synchronize()
    start = time.perf_counter()
    out = bev_sum_pool(x, lift.bev_index, lift.num_cells, method)  # (B*H*W, C)
    out.backward(grad)
    if device == "cuda":
        torch.cuda.synchronize()
    return (time.perf_counter() - start) * 1e3


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--dtype", default="float32", choices=["float32", "bfloat16"])
    parser.add_argument("--device", default=None, help="cpu, cuda (default: both when CUDA is present)")
    args = parser.parse_args()
    devices = [args.device] if args.device else ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])
    dtype = getattr(torch, args.dtype)
    print(f"torch {torch.__version__}, threads {torch.get_num_threads()}, features {args.dtype}, C = 64")
    for device in devices:
        for name, lift in cases(device).items():
            g = torch.Generator().manual_seed(1)
            values = torch.randn(len(lift.bev_index), 64, generator=g).to(device, dtype)  # (P, C)
            grad = torch.randn(lift.num_cells, 64, generator=g).to(device)  # (B*H*W, C)
            occupied = torch.unique(lift.bev_index).numel()
            print(f"\n{device} {name}: {len(lift.bev_index)} points in {occupied} of {lift.num_cells} cells")
            times = {method: [] for method in METHODS}
            for k in range(args.repeats + 3):
                for method in METHODS:  # interleaved, so that load changes hit every method alike
                    ms = one_run(method, values, lift, grad, device)
                    if k >= 3:  # warm-up runs dropped
                        times[method].append(ms)
            base = statistics.median(times[METHODS[0]])
            for method in METHODS:
                ms = statistics.median(times[method])
                print(f"  {method:12s} {ms:9.2f} ms (min {min(times[method]):7.2f})   x{base / ms:5.2f} vs QuickCumsum")


if __name__ == "__main__":
    main()
