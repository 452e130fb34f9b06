"""Benchmark: ``laptnet train`` and eval samples/s (data loading included) against the
Lift-Splat-Shoot recipe's bare training step and a plain fp32 NCHW forward, in one run.

Measures only, asserts nothing. Also prints the arithmetic of a step (GFLOP, counted by
torch.utils.flop_counter) against this CPU's fp32 matrix-product peak: how far any fp32 variant
of the step can get. Builds a synthetic dataset per size, runs gen-gt and
precompute-depth on it, then for each size:

- ``recipe``: the LSS recipe's training step (baseline): LAPTNet with a ResNet-18 trunk, fp32,
  NCHW, QuickCumsum pooling, torch's default Adam and threads; forward + loss + backward + Adam
  on one batch already in memory (no loading at all);
- ``train``: the real ``laptnet train`` (LAPTNet) in its own process with today's defaults
  (``laptnet_cli.device``: threads, loader workers, channels_last, Adam's kernel, chosen per CPU),
  samples/s as the loop reports it in metrics.jsonl for its second window of ``--steps`` steps
  (the steady state: the first holds the start and warm-up), loading included;
- ``before``: the same run with the defaults before issue 24 (``--baseline-defaults``, on by
  default: channels_last everywhere, torch's default Adam, two loader workers on a CPU, torch's
  default threads, no image cache), so that before/after come from one run on one machine;
- ``eval``: samples/s of eval's forward (the checkpoint of the ``train`` run, eval's model layout,
  channels_last, and its precision for this CPU, its loader with the default workers) and of a
  plain fp32 NCHW forward of the same model with the same loader (``plain``); ``eval nchw``:
  eval's precision in the layout that training picks on this CPU (``channels_last_pays``).

``--workers 0 1 2`` adds a ``train`` run per worker count (``--threads N`` fixes the threads of
those runs). Sizes: ``paper`` (batch 4, 6 cameras, 128 x 352, 200 x 200 grid of 0.5 m, C 64,
widths 64, ResNet-18: the issue's reference step) and the demo's two (laptnet_cli/demo.py).
Usage: ``python bench/bench_train.py [--sizes quick demo paper] [--steps 6] [--no-baseline-defaults]
[--lss] [--workers 0 1 2] [--threads N]``. Print ``uptime`` before: the figures are for an idle machine.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
CLASSES = ("vehicle", "human", "movable_object", "drivable_area", "walkway")


def legacy_defaults() -> None:
    """Put back the defaults of laptnet_cli.device before issue 24 (in a child process, before the
    training code is imported): channels_last on every device, torch's default Adam (one op per
    tensor on a CPU), up to two loader workers on a CPU, torch's default intra-op threads."""
    import torch

    from laptnet_cli import device
    from laptnet_cli.runtime import default_workers

    threads = torch.get_num_threads()
    device.channels_last_pays = lambda dev, precision: True
    device.adam_options = lambda dev: {}
    device.default_loader_workers = lambda dev: default_workers() if dev.type == "cuda" else min(2, default_workers())
    device.threads_for_step = lambda dev, workers, requested=None: threads


def child(spec: str, args: list) -> None:
    """``--child SPEC -- ARGS``: run ``laptnet ARGS`` in this process after SPEC's changes
    (``{"legacy": bool, "threads": N or null}``)."""
    sys.path.insert(0, str(ROOT))
    spec = json.loads(spec)
    if spec.get("legacy"):
        legacy_defaults()
    if spec.get("threads"):
        from laptnet_cli import device

        n = int(spec["threads"])
        device.threads_for_step = lambda dev, workers, requested=None: device.set_threads(n)
    from laptnet_cli.cli import main

    main(args)


def build_batch(reader, tokens, n):
    import torch

    from laptnet_cli.batches.collate import collate, to_device

    return to_device(collate([reader.read(t) for t in tokens[:n]]), torch.device("cpu"), False)


def recipe_step(reader, tokens, size, steps: int) -> tuple[float, float]:
    """(samples/s, GFLOP a step) of the LSS recipe's step (fp32, NCHW, QuickCumsum) on an in-memory
    batch. The GFLOP (forward + backward of convolutions and matrix products, counted by
    torch.utils.flop_counter on the untimed warm-up step) is the arithmetic every variant of the
    step has to do."""
    import torch
    from torch.utils.flop_counter import FlopCounterMode

    from laptnet_cli.batches.forward import forward
    from laptnet_cli.model import ModelConfig, build_model

    batch = build_batch(reader, tokens, size["batch"])
    cfg = ModelConfig(encoder="resnet18", channels=size["channels"], encoder_base_width=size["width"],
                      decoder_width=size["width"], n_classes=batch["target"].shape[1], xbound=size["grid"],
                      ybound=size["grid"], pool="cumsum")
    torch.manual_seed(0)
    model = build_model(cfg)
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    loss_fn = torch.nn.BCEWithLogitsLoss()
    times, counter = [], FlopCounterMode(display=False)
    for i in range(steps + 1):
        t0 = time.perf_counter()
        with counter if i == 0 else contextlib.nullcontext():  # the first step warms up, and is counted
            loss = loss_fn(forward(model, batch, (16,)), batch["target"])
            opt.zero_grad()
            loss.backward()
        opt.step()
        if i:
            times.append(time.perf_counter() - t0)
    return size["batch"] / (sum(times) / len(times)), counter.get_total_flops() / 1e9


def matmul_gflops(n: int = 2048, repeats: int = 10) -> float:
    """fp32 GFLOP/s of an n x n matrix product with torch's threads: this CPU's practical peak."""
    import torch

    a, b = torch.randn(n, n), torch.randn(n, n)
    for _ in range(3):
        a @ b
    t0 = time.perf_counter()
    for _ in range(repeats):
        a @ b
    return 2 * n**3 * repeats / (time.perf_counter() - t0) / 1e9


def train_rate(data, gt, depth, run, model: str, size, steps: int, legacy: bool, workers=None, threads=None) -> float:
    """samples/s of ``laptnet train`` run as a user runs it: its own process (a second training in
    one process measured up to 25 % slower), two windows of ``steps``; the loop's samples/s of the
    second window is the steady state (the first holds the loader workers' start and warm-up)."""
    args = ["train", "--dataroot", str(data), "--version", "v1.0-synth", "--gt", str(gt), "--depth", str(depth),
            "--out", str(run), "--model", model, "--encoder", "resnet18", "--channels", str(size["channels"]),
            "--encoder-width", str(size["width"]), "--decoder-width", str(size["width"]),
            "--batch-size", str(size["batch"]), "--steps", str(2 * steps), "--val-every", str(steps),
            "--val-split", "", "--overwrite", "--precision", "auto"]
    if workers is not None:
        args += ["--workers", str(workers)]
    if legacy:  # before issue 24 there was no image cache: every epoch decoded its JPEGs again
        args += ["--image-cache", "0"]
    spec = json.dumps({"legacy": legacy, "threads": threads})
    subprocess.run([sys.executable, str(Path(__file__).resolve()), "--child", spec, "--", *args], check=True,
                   capture_output=True, cwd=ROOT)
    lines = [json.loads(line) for line in (Path(run) / "metrics.jsonl").read_text().splitlines()]
    return lines[-1]["samples_per_second"]


def eval_rates(reader, tokens, checkpoint, batches: int) -> dict:
    """samples/s of eval's forward (channels_last, eval's precision on this CPU; and in the layout
    training picks here) and of a plain fp32 NCHW forward of the same model, each over the same
    loader (EvalSamples, eval's default workers), the loader included."""
    import torch

    from laptnet_cli.batches.collate import batch_problems, collate_eval, to_device
    from laptnet_cli.batches.forward import forward
    from laptnet_cli.batches.reader import EvalSamples
    from laptnet_cli.checkpoint import load_checkpoint, model_from_checkpoint
    from laptnet_cli.device import (
        autocast,
        channels_last_pays,
        default_loader_workers,
        loader_options,
        resolve_precision,
        threads_for_step,
    )

    cpu = torch.device("cpu")
    ckpt = load_checkpoint(checkpoint)
    factors = tuple(int(d) for d in ckpt["downsample"])
    precision = resolve_precision("auto", cpu)
    workers = default_loader_workers(cpu)
    threads_for_step(cpu, workers)
    order = (tokens * (1 + batches * 4 // max(1, len(tokens))))[: batches * 4]
    # eval's layout is channels_last on every CPU (laptnet_cli.checkpoint.model_from_checkpoint): for a
    # forward alone it was 1.2x faster than NCHW in fp32 on an AVX2 CPU too; "eval nchw" is the
    # training layout channels_last_pays picks there.
    recipes = {"eval": (True, precision), "eval nchw": (channels_last_pays(cpu, precision), precision),
               "plain": (False, "fp32")}
    out = {}
    for name, (channels_last, prec) in recipes.items():
        model = model_from_checkpoint(ckpt, cpu, channels_last=channels_last)
        loader = torch.utils.data.DataLoader(EvalSamples(reader, order), batch_size=4, shuffle=False,
                                             collate_fn=collate_eval, **loader_options(workers, cpu))
        samples, start = 0, None
        with torch.no_grad():
            for k, batch in enumerate(loader):
                batch_problems(batch)
                if k == 1:  # the first batch warms up (and starts the workers)
                    samples, start = 0, time.perf_counter()
                batch = to_device(batch, cpu, channels_last)
                with autocast(cpu, prec):
                    forward(model, batch, factors).float()
                samples += int(batch["target"].shape[0])
        out[name] = samples / max(time.perf_counter() - start, 1e-9)
    return out


def sizes() -> dict:
    from laptnet_cli import demo

    out = {"paper": dict(image=(1600, 900), final_dim=(128, 352), grid=(-50.0, 50.0, 0.5), batch=4, channels=64,
                         width=64)}
    for name, s in (("demo", demo.DEFAULT), ("quick", demo.QUICK)):
        out[name] = dict(image=s.image_size, final_dim=s.final_dim, grid=s.xbound, batch=s.batch_size,
                         channels=s.channels, width=s.encoder_width)
    return out


def prepare(base: Path, size: dict):
    from laptnet_cli.batches.reader import SampleReader
    from laptnet_cli.conventions import GridConfig
    from laptnet_cli.depth.format import DepthMaps
    from laptnet_cli.depth.stage import precompute_depth
    from laptnet_cli.gt.stage import generate_gt
    from laptnet_cli.nuscenes import NuScenesDataset
    from laptnet_cli.synth import generate_dataset

    data = base / "data"
    base.mkdir(parents=True)
    generate_dataset(data, scenes=1, samples_per_scene=max(8, 2 * size["batch"]), image_size=size["image"],
                     progress=False, workers=2)
    grid = GridConfig(size["grid"], size["grid"])
    generate_gt(data, "v1.0-synth", base / "gt", grid=grid, progress=False, workers=1)
    precompute_depth(data, "v1.0-synth", base / "depth", final_dim=size["final_dim"], progress=False, workers=1)
    dataset = NuScenesDataset(data, "v1.0-synth")
    depth = DepthMaps.open(base / "depth")
    reader = SampleReader(dataset, base / "gt", base / "depth", CLASSES, (16,), depth.preprocessing, grid)
    return data, reader, [s.token for s in dataset.samples()]


def main() -> None:
    if "--child" in sys.argv:
        k = sys.argv.index("--child")
        child(sys.argv[k + 1], sys.argv[sys.argv.index("--") + 1:])
        return
    sys.path.insert(0, str(ROOT))
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", nargs="+", default=["quick", "demo", "paper"])
    parser.add_argument("--steps", type=int, default=6, help="training steps per window (two windows a run)")
    parser.add_argument("--baseline-defaults", action=argparse.BooleanOptionalAction, default=True,
                        help="also train with the defaults before issue 24 (the 'before' column)")
    parser.add_argument("--lss", action="store_true", help="also train the LSS baseline (today's defaults)")
    parser.add_argument("--workers", type=int, nargs="*", default=[], help="extra train runs at these --workers")
    parser.add_argument("--threads", type=int, default=None, help="intra-op threads of the --workers runs")
    parser.add_argument("--eval-batches", type=int, default=6)
    args = parser.parse_args()

    import torch

    from laptnet_cli.conventions import GridConfig
    from laptnet_cli.device import cpu_has_fast_bf16, resolve_precision

    print(f"cpu: {torch.backends.cpu.get_cpu_capability()}, native bf16 {cpu_has_fast_bf16()}, "
          f"{os.cpu_count()} CPUs, auto precision {resolve_precision('auto', torch.device('cpu'))}; "
          f"load {os.getloadavg()[0]:.2f}", flush=True)
    table = sizes()
    peak = matmul_gflops()
    print(f"fp32 matmul peak (2048 x 2048, {torch.get_num_threads()} threads): {peak:.0f} GFLOP/s", flush=True)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for name in args.sizes:
            size, base = table[name], Path(tmp) / name
            data, reader, tokens = prepare(base, size)
            common = (data, base / "gt", base / "depth")
            recipe, gflop = recipe_step(reader, tokens, size, max(2, args.steps // 2))
            row = {"size": name, "recipe": recipe}
            row["train"] = train_rate(*common, base / "run", "laptnet", size, args.steps, False)
            if args.baseline_defaults:
                row["before"] = train_rate(*common, base / "run_before", "laptnet", size, args.steps, True)
            if args.lss:
                row["lss"] = train_rate(*common, base / "run_lss", "lss", size, args.steps, False)
            for w in args.workers:
                row[f"workers {w}"] = train_rate(*common, base / f"run_w{w}", "laptnet", size, args.steps, False,
                                                 workers=w, threads=args.threads)
            row.update(eval_rates(reader, tokens, base / "run" / "last.pt", args.eval_batches))
            rows.append(row)
            print(f"{name}: " + ", ".join(f"{k} {v:.2f}" for k, v in row.items() if k != "size")
                  + f" samples/s (load {os.getloadavg()[0]:.2f})", flush=True)
            per_sample = gflop / size["batch"]
            print(f"{name}: {gflop:.1f} GFLOP a step ({per_sample:.2f} a sample, forward + backward); the recipe "
                  f"computes {per_sample * row['recipe']:.0f} GFLOP/s and train {per_sample * row['train']:.0f} "
                  f"({per_sample * row['train'] / peak:.0%} of the matmul peak; at 100 % train would be "
                  f"{peak / per_sample / row['recipe']:.1f}x the recipe)", flush=True)
    print()
    extra = [k for k in rows[0] if k.startswith(("lss", "workers"))]
    head = f"{'size':6s} {'image':>9s} {'grid':>8s} {'C/width':>8s} {'recipe':>8s} {'train':>7s} {'x':>5s}"
    if args.baseline_defaults:
        head += f" {'before':>7s} {'x':>5s} {'after/before':>12s}"
    head += "".join(f" {k:>10s}" for k in extra)
    head += f" {'eval':>7s} {'eval nchw':>10s} {'plain':>7s} {'x':>5s}"
    print(head)
    for row in rows:
        size = table[row["size"]]
        g = GridConfig(size["grid"], size["grid"])
        line = (f"{row['size']:6s} {size['final_dim'][0]:>4d}x{size['final_dim'][1]:<4d} {g.H:>4d}x{g.W:<3d} "
                f"{size['channels']:>3d}/{size['width']:<4d} {row['recipe']:8.2f} {row['train']:7.2f} "
                f"{row['train'] / row['recipe']:5.2f}")
        if args.baseline_defaults:
            line += f" {row['before']:7.2f} {row['before'] / row['recipe']:5.2f} {row['train'] / row['before']:12.2f}"
        line += "".join(f" {row[k]:10.2f}" for k in extra)
        line += f" {row['eval']:7.2f} {row['eval nchw']:10.2f} {row['plain']:7.2f} {row['eval'] / row['plain']:5.2f}"
        print(line)
    print("samples/s; recipe = fp32 NCHW QuickCumsum step without loading; train/before = the real loop with "
          "loading (x: / recipe); eval = eval's forward with its loader, plain = fp32 NCHW forward, same loader")


if __name__ == "__main__":
    main()
