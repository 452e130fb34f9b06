"""Benchmark: eval's forward with BatchNorm folded into the convolutions (``eval --fold-bn``, the default)
against the same model unfolded, at the demo sizes (laptnet_cli/demo.py), in one run.

Measures only, asserts nothing. The forward alone (eval's layout, channels_last, and eval's precision
for this CPU) on batches of 4 real samples already in memory (a synthetic dataset made by
bench_train.prepare), the model built from the demo's model settings with random weights and
non-trivial BatchNorm statistics (the speed does not depend on the values). Alternates folded and
unfolded repeats and keeps each one's best, so a loaded machine's noise hits both alike.
Usage: ``python bench/bench_fold.py [--sizes quick demo] [--repeats 5]``.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    sys.path.insert(0, str(ROOT))
    sys.path.insert(0, str(ROOT / "bench"))
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", nargs="+", default=["quick", "demo"])
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()

    import torch
    from bench_train import CLASSES, prepare, sizes

    from laptnet_cli.batches.collate import collate, to_device
    from laptnet_cli.batches.forward import forward
    from laptnet_cli.device import autocast, resolve_precision
    from laptnet_cli.eval.predict import fold_checked
    from laptnet_cli.model import ModelConfig, build_model

    cpu = torch.device("cpu")
    precision = resolve_precision("auto", cpu)
    print(f"cpu: {torch.backends.cpu.get_cpu_capability()}, {os.cpu_count()} CPUs, eval precision {precision}; "
          f"load {os.getloadavg()[0]:.2f}; torch threads {torch.get_num_threads()}", flush=True)
    for name in args.sizes:
        size = sizes()[name]
        with tempfile.TemporaryDirectory() as tmp:
            _, reader, tokens = prepare(Path(tmp) / name, size)
            batch = to_device(collate([reader.read(t) for t in tokens[:4]]), cpu, True)
        g = size["grid"]
        mcfg = ModelConfig(model="laptnet", encoder="resnet18", channels=size["channels"], factors=(16,),
                           encoder_base_width=size["width"], decoder_width=size["width"], n_classes=len(CLASSES),
                           xbound=tuple(g), ybound=tuple(g))
        torch.manual_seed(0)
        model = build_model(mcfg).to(memory_format=torch.channels_last).eval()
        for m in model.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                m.running_var.uniform_(0.5, 2.0)
                m.running_mean.normal_(0, 0.3)

        def run(m, b=batch):
            with autocast(cpu, precision):
                return forward(m, b, (16,)).float()

        with torch.no_grad():
            folded = fold_checked(model, run, run(model), None, precision)
            assert folded is not model, "the fold failed its check"
            best = {"unfolded": float("inf"), "folded": float("inf")}
            for _ in range(args.repeats):
                for label, m in (("unfolded", model), ("folded", folded)):
                    run(m)  # warm
                    start = time.perf_counter()
                    run(m)
                    best[label] = min(best[label], time.perf_counter() - start)
        print(f"{name}: batch 4, {size['final_dim'][0]}x{size['final_dim'][1]}, grid step {g[2]} m, "
              f"C {size['channels']}, width {size['width']}: unfolded {4 / best['unfolded']:.2f} samples/s, folded "
              f"{4 / best['folded']:.2f} samples/s: {best['unfolded'] / best['folded']:.2f}x", flush=True)


if __name__ == "__main__":
    main()
