"""Benchmark: one training step (forward + BCE loss + backward + Adam) of LAPTNet or LSS on CPU/CUDA.

Measures only, asserts nothing; the recipes' steps are interleaved and the median (and min) reported, so that a load
change on a shared machine hits every recipe alike. Random images and a nuScenes-like six-camera rig (see
bench_bev_pool.py) with 60% of the feature cells holding a LiDAR depth. Recipes, each applied on
top of the one before, so that every ratio says what one change buys:

- ``lss-recipe`` (baseline): float32, NCHW everywhere, QuickCumsum pooling (what the LSS code does);
- ``+index_add``: index_add_ pooling;
- ``+bf16``: ``torch.autocast(dtype=bfloat16)`` (pooling still accumulates in float32);
- ``+bev_cl``: the pooled BEV map handed to the decoder as the channels_last view that pooling
  produces, instead of an NCHW copy; weights stay NCHW (since issue 24 an NCHW decoder copies the
  view to NCHW by default, ``BevDecoder.follow_weights_layout``: NCHW fp32 is the default only
  where bf16 is not native, see docs/train.md);
- ``+channels_last``: the whole model (weights) and the images in channels_last as well.

Sizes: ``paper`` (batch 4, 6 cameras, 128 x 352, 200 x 200 grid, C 64, ResNet widths 64),
``w32`` (the same with widths 32), ``demo`` (batch 2, 64 x 176, 96 x 96 grid of 1 m, widths 16).

Measured on a shared 2-core Sapphire Rapids VM (AMX-bf16), torch 2.13 CPU, ``--threads 1``, LAPTNet
ResNet-18 at ``paper`` size: lss-recipe 10.16 s/step, +bev_cl 2.46 s, +channels_last 2.23 s (x4.55).
With EfficientNet-B0 bf16 buys nothing on this CPU (depthwise convs), so CPU demos use resnet18.

Usage: ``python bench/bench_model.py [--sizes paper w32 demo] [--model laptnet|lss]
[--encoder resnet18|efficientnet-b0] [--factors 16 8] [--steps 3] [--threads N] [--recipes ...]``
"""

from __future__ import annotations

import argparse
import contextlib
import statistics
import time

import torch
from bench_bev_pool import nuscenes_like_rig

from laptnet_cli.model import ModelConfig, build_model

SIZES = {
    "paper": {"B": 4, "hw": (128, 352), "grid": (-50.0, 50.0, 0.5), "width": 64},
    "w32": {"B": 4, "hw": (128, 352), "grid": (-50.0, 50.0, 0.5), "width": 32},
    "demo": {"B": 2, "hw": (64, 176), "grid": (-48.0, 48.0, 1.0), "width": 16},
}
RECIPES = {  # name: (pool, bf16 autocast, channels_last BEV map, channels_last model)
    "lss-recipe": ("cumsum", False, False, False),
    "+index_add": ("index_add", False, False, False),
    "+bf16": ("index_add", True, False, False),
    "+bev_cl": ("index_add", True, True, False),
    "+channels_last": ("index_add", True, True, True),
}


def inputs(size, factors, device):
    B, (fH, fW) = size["B"], size["hw"]
    inv_k, poses = nuscenes_like_rig(B, device)
    scale = torch.diag(torch.tensor([fW / 352, fH / 128, 1.0], device=device))  # K' of a smaller crop
    inv_k = inv_k @ torch.linalg.inv(scale)
    g = torch.Generator().manual_seed(0)
    images = torch.randn(B, 6, 3, fH, fW, generator=g).to(device)
    depth = {}
    for d in factors:
        z = torch.rand(B, 6, fH // d, fW // d, generator=g) * 50 + 1
        z[torch.rand(z.shape, generator=g) > 0.6] = 0
        depth[d] = z.half().to(device)
    return images, depth, inv_k, poses


def make_step(args, size, recipe, device):
    """One recipe's model, optimiser and inputs -> a function that runs one training step."""
    pool, bf16, bev_cl, channels_last = RECIPES[recipe]
    config = ModelConfig(
        model=args.model,
        encoder=args.encoder,
        factors=tuple(args.factors),
        decoder_width=size["width"],
        encoder_base_width=size["width"] if args.encoder == "resnet18" else 64,
        head_channels=8 * size["width"],
        xbound=size["grid"],
        ybound=size["grid"],
        pool=pool,
    )
    torch.manual_seed(0)
    model = build_model(config).to(device)
    if channels_last:
        model = model.to(memory_format=torch.channels_last)
    if not bev_cl:  # an NCHW copy of the pooled map, as LSS's code hands it over
        decode = model.decoder.forward
        model.decoder.forward = lambda bev: decode(bev.contiguous())
    else:  # the channels_last view itself, also into NCHW weights (the decoder copies it by default)
        model.decoder.follow_weights_layout = False
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    images, depth, inv_k, poses = inputs(size, config.factors, device)
    H = round((size["grid"][1] - size["grid"][0]) / size["grid"][2])
    target = (torch.rand(size["B"], config.n_classes, H, H) > 0.8).float().to(device)
    autocast = torch.autocast(device, dtype=torch.bfloat16) if bf16 else contextlib.nullcontext()

    def step():
        if device == "cuda":
            torch.cuda.synchronize()
        start = time.perf_counter()
        with autocast:
            logits = model(images, depth, inv_k, poses)  # (B, n_classes, H, W)
        loss = torch.nn.functional.binary_cross_entropy_with_logits(logits.float(), target)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        if device == "cuda":
            torch.cuda.synchronize()
        return time.perf_counter() - start

    return step


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", nargs="+", default=["demo", "w32", "paper"], choices=list(SIZES))
    parser.add_argument("--recipes", nargs="+", default=list(RECIPES), choices=list(RECIPES))
    parser.add_argument("--model", default="laptnet", choices=["laptnet", "lss"])
    parser.add_argument("--encoder", default="resnet18", choices=["resnet18", "efficientnet-b0"])
    parser.add_argument("--factors", nargs="+", type=int, default=[16])
    parser.add_argument("--steps", type=int, default=3)
    parser.add_argument("--warmup", type=int, default=1)
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's choice)")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)  # 1 is steadier on a machine shared with other jobs
    print(f"torch {torch.__version__}, {args.device}, threads {torch.get_num_threads()}, {args.model} {args.encoder}")
    for name in args.sizes:
        size = SIZES[name]
        print(
            f"\n{name}: batch {size['B']}, 6 cams {size['hw'][0]}x{size['hw'][1]}, grid {size['grid']}, "
            f"widths {size['width']}"
        )
        steps = {recipe: make_step(args, size, recipe, args.device) for recipe in args.recipes}
        times = {recipe: [] for recipe in args.recipes}
        for k in range(args.warmup + args.steps):
            for recipe, step in steps.items():  # interleaved: a load change on a shared machine hits all alike
                t = step()
                if k >= args.warmup:
                    times[recipe].append(t)
        base = statistics.median(times[args.recipes[0]])
        for recipe in args.recipes:
            s, best = statistics.median(times[recipe]), min(times[recipe])
            print(
                f"  {recipe:15s} {s:8.3f} s/step (min {best:.3f})  {size['B'] / s:7.2f} samples/s  "
                f"x{base / s:5.2f} vs {args.recipes[0]}"
            )


if __name__ == "__main__":
    main()
