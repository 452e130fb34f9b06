"""Benchmark: ``laptnet train`` samples/s (data loading included) against the Lift-Splat-Shoot
recipe's bare training step (no loading), side by side in one process.

Measures only, asserts nothing. Builds a synthetic dataset at the nuScenes image size, runs
gen-gt and precompute-depth on it, then for each size:

- ``lss-recipe step`` (baseline): LAPTNet with a ResNet-18 trunk, float32, NCHW, QuickCumsum
  pooling; forward + loss + backward + Adam on one batch already in memory (no loading at all);
- ``laptnet train`` / ``lss train``: the real command in its own process, with its defaults (bf16
  autocast and channels_last on CPU, index_add_ pooling, two loader workers),
  samples/s as the loop reports it in metrics.jsonl for its second window of ``--steps`` steps
  (the steady state: the first holds the workers' start and warm-up), loading included.

Sizes: ``paper`` (batch 4, 6 cameras, 128 x 352, 200 x 200 grid of 0.5 m, C 64, widths 64,
ResNet-18 trunk: the issue's reference step) and the demo's two sizes (laptnet_cli/demo.py).
Usage: ``python bench/bench_train.py [--sizes paper demo quick] [--steps 6]``.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path


def recipe_step_rate(reader, tokens, size, steps: int) -> float:
    """samples/s of the LSS recipe's step (fp32, NCHW, QuickCumsum) on an in-memory batch."""
    import torch

    from laptnet_cli.batches.collate import collate, to_device
    from laptnet_cli.eval.predict import forward
    from laptnet_cli.model import ModelConfig, build_model

    batch = to_device(collate([reader.read(t) for t in tokens[: size["batch"]]]), torch.device("cpu"), False)
    cfg = ModelConfig(
        encoder="resnet18",
        channels=size["channels"],
        encoder_base_width=size["width"],
        decoder_width=size["width"],
        n_classes=batch["target"].shape[1],
        xbound=size["grid"],
        ybound=size["grid"],
        pool="cumsum",
    )
    torch.manual_seed(0)
    model = build_model(cfg)
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    loss_fn = torch.nn.BCEWithLogitsLoss()
    times = []
    for i in range(steps + 1):
        t0 = time.perf_counter()
        loss = loss_fn(forward(model, batch, (16,)), batch["target"])
        opt.zero_grad()
        loss.backward()
        opt.step()
        if i:  # the first step warms up
            times.append(time.perf_counter() - t0)
    return size["batch"] / (sum(times) / len(times))


def train_rate(data, gt, depth, run, model: str, size, steps: int) -> float:
    """samples/s of ``laptnet train`` run as a user runs it: its own process (a second training in
    one process measured up to 25 % slower), two windows of ``steps``; the loop's samples/s of the
    second window is the steady state (the first holds the loader workers' start and warm-up)."""
    import subprocess
    import sys

    args = ["train", "--dataroot", str(data), "--version", "v1.0-synth", "--gt", str(gt), "--depth", str(depth),
            "--out", str(run), "--model", model, "--encoder", "resnet18", "--channels", str(size["channels"]),
            "--encoder-width", str(size["width"]), "--decoder-width", str(size["width"]),
            "--batch-size", str(size["batch"]), "--steps", str(2 * steps), "--val-every", str(steps),
            "--val-split", "", "--overwrite"]
    subprocess.run([sys.executable, "-m", "laptnet_cli", *args], check=True, capture_output=True)
    lines = [json.loads(line) for line in (Path(run) / "metrics.jsonl").read_text().splitlines()]
    return lines[-1]["samples_per_second"]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", nargs="+", default=["paper", "demo", "quick"])
    parser.add_argument("--steps", type=int, default=6, help="training steps per measurement")
    args = parser.parse_args()

    from laptnet_cli import demo
    from laptnet_cli.batches.reader import SampleReader
    from laptnet_cli.conventions import GridConfig
    from laptnet_cli.depth.format import DepthMaps
    from laptnet_cli.depth.stage import precompute_depth
    from laptnet_cli.gt.stage import generate_gt
    from laptnet_cli.nuscenes import NuScenesDataset
    from laptnet_cli.synth import generate_dataset

    sizes = {
        "paper": dict(image=(1600, 900), final_dim=(128, 352), grid=(-50.0, 50.0, 0.5), batch=4, channels=64, width=64),
    }
    for name, s in (("demo", demo.DEFAULT), ("quick", demo.QUICK)):
        sizes[name] = dict(
            image=s.image_size,
            final_dim=s.final_dim,
            grid=s.xbound,
            batch=s.batch_size,
            channels=s.channels,
            width=s.encoder_width,
        )
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for name in args.sizes:
            size = sizes[name]
            base = Path(tmp) / name
            data = base / "data"
            base.mkdir(parents=True)
            generate_dataset(
                data,
                scenes=1,
                samples_per_scene=max(8, 2 * size["batch"]),
                image_size=size["image"],
                progress=False,
                workers=2,
            )
            grid = GridConfig(size["grid"], size["grid"])
            generate_gt(data, "v1.0-synth", base / "gt", grid=grid, progress=False, workers=1)
            precompute_depth(data, "v1.0-synth", base / "depth", final_dim=size["final_dim"], progress=False, workers=1)
            dataset = NuScenesDataset(data, "v1.0-synth")
            depth = DepthMaps.open(base / "depth")
            reader = SampleReader(
                dataset,
                base / "gt",
                base / "depth",
                ("vehicle", "human", "movable_object", "drivable_area", "walkway"),
                (16,),
                depth.preprocessing,
                grid,
            )
            tokens = [s.token for s in dataset.samples()]
            recipe = recipe_step_rate(reader, tokens, size, max(2, args.steps // 2))
            # the train split: every scene of a one-scene synthetic dataset is 'train'
            laptnet = train_rate(data, base / "gt", base / "depth", base / "run_laptnet", "laptnet", size, args.steps)
            lss = train_rate(data, base / "gt", base / "depth", base / "run_lss", "lss", size, args.steps)
            rows.append((name, size, recipe, laptnet, lss))
            print(f"{name}: recipe {recipe:.2f}, laptnet {laptnet:.2f}, lss {lss:.2f} samples/s", flush=True)
    print(
        f"\n{'size':6s} {'image':>9s} {'grid':>8s} {'C/width':>8s} {'recipe step':>12s} {'laptnet train':>14s} "
        f"{'x':>6s} {'lss train':>10s} {'x':>6s}"
    )
    for name, size, recipe, laptnet, lss in rows:
        g = GridConfig(size["grid"], size["grid"])
        print(
            f"{name:6s} {size['final_dim'][0]:>4d}x{size['final_dim'][1]:<4d} {g.H:>4d}x{g.W:<3d} "
            f"{size['channels']:>3d}/{size['width']:<4d} {recipe:12.2f} {laptnet:14.2f} {laptnet / recipe:6.2f} "
            f"{lss:10.2f} {lss / recipe:6.2f}"
        )
    print("samples/s; recipe = fp32 NCHW QuickCumsum step without loading; train = the real loop with loading")


if __name__ == "__main__":
    main()
