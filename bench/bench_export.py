"""Benchmark: eval's forward of an exported model in onnxruntime against the same model in torch, on CPU.

Measures only, asserts nothing. One model per size, exported exactly as ``laptnet export --format onnx`` does
(:func:`laptnet_cli.export.stage.onnx_bytes` of :class:`~laptnet_cli.export.graph.NamedInputs`), run on the
same inputs: random images, a nuScenes-like six-camera rig (bench_bev_pool.py) with 60% of the feature cells
holding a LiDAR depth. torch runs eval's forward as eval does on a CPU without native bf16 (fp32, no_grad,
NCHW, BatchNorm folded into the convs: eval's --fold-bn default, laptnet_cli/model/fold.py), and unfolded
(``torch-unfolded``, --no-fold-bn); onnxruntime a CPUExecutionProvider session with all graph optimisations.
All on the same number of intra-op threads; the runtimes' calls are interleaved and the median (and min)
reported, so that a load change on a shared machine hits all alike. The logits are compared too (max
|difference| / max |logit|).

Sizes (eval's batch of 4, 6 cameras):
``demo``: the default demo's LAPTNet (ResNet-18 widths 16, C 32, decoder 16), 128 x 352 images, 128 x 128 grid of 0.5 m;
``paper``: the paper's LAPTNet (EfficientNet-B0, C 64, decoder 64), 128 x 352 images, 200 x 200 grid of 0.5 m.

Usage: ``python bench/bench_export.py [--sizes demo paper] [--model laptnet|lss] [--reps 5] [--threads N]``
"""

from __future__ import annotations

import argparse
import platform
import statistics
import time

import numpy as np
import torch
from bench_bev_pool import nuscenes_like_rig

from laptnet_cli.eval.predict import fold_checked
from laptnet_cli.export.graph import NamedInputs, input_specs
from laptnet_cli.export.stage import onnx_bytes
from laptnet_cli.model import ModelConfig, build_model

SIZES = {
    "demo": {"encoder": "resnet18", "encoder_base_width": 16, "channels": 32, "decoder_width": 16,
             "grid": (-32.0, 32.0, 0.5)},
    "paper": {"encoder": "efficientnet-b0", "encoder_base_width": 64, "channels": 64, "decoder_width": 64,
              "grid": (-50.0, 50.0, 0.5)},
}
FINAL_DIM, B = (128, 352), 4


def _inputs(config, specs):
    inv_k, poses = nuscenes_like_rig(B)
    g = torch.Generator().manual_seed(0)
    values = {"images": torch.randn(B, 6, 3, *FINAL_DIM, generator=g), "inv_intrinsics": inv_k, "grid_from_cam": poses}
    for d in config.factors:
        z = torch.rand(B, 6, FINAL_DIM[0] // d, FINAL_DIM[1] // d, generator=g) * 50 + 1
        z[torch.rand(z.shape, generator=g) > 0.6] = 0
        values[f"depth_{d}"] = z
    return tuple(values[s["name"]] for s in specs)


def _cpu_name() -> str:
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown CPU"


def main():
    import onnxruntime as ort

    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--sizes", nargs="+", default=["demo", "paper"], choices=list(SIZES))
    parser.add_argument("--model", default="laptnet", choices=["laptnet", "lss"])
    parser.add_argument("--reps", type=int, default=5)
    parser.add_argument("--threads", type=int, default=torch.get_num_threads())
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    print(f"CPU: {_cpu_name()}, {args.threads} threads; torch {torch.__version__}, onnxruntime {ort.__version__}")
    for name in args.sizes:
        size = SIZES[name]
        config = ModelConfig(model=args.model, encoder=size["encoder"], encoder_base_width=size["encoder_base_width"],
                             channels=size["channels"], decoder_width=size["decoder_width"], xbound=size["grid"],
                             ybound=size["grid"])
        torch.manual_seed(0)
        module = NamedInputs(build_model(config).eval(), config, FINAL_DIM).eval()
        specs = input_specs(config, FINAL_DIM)
        x = _inputs(config, specs)
        t0 = time.perf_counter()
        data = onnx_bytes(module, x, specs, 18, name)
        export_s = time.perf_counter() - t0
        options = ort.SessionOptions()
        options.intra_op_num_threads, options.inter_op_num_threads = args.threads, 1
        session = ort.InferenceSession(data, options, providers=["CPUExecutionProvider"])
        feed = {s["name"]: v.numpy() for s, v in zip(specs, x, strict=True)}

        with torch.no_grad():
            folded = fold_checked(module, lambda m, x=x: m(*x), module(*x), None)  # as eval folds (checked)

        def run_torch(module=folded, x=x):
            with torch.no_grad():
                return module(*x).numpy()

        def run_unfolded(module=module, x=x):
            with torch.no_grad():
                return module(*x).numpy()

        def run_ort(session=session, feed=feed):
            return session.run(["logits"], feed)[0]

        want, got = run_torch(), run_ort()  # warm-up (and the comparison)
        run_unfolded()
        err = float(np.abs(got - want).max() / np.abs(want).max())
        times = {"torch": [], "torch-unfolded": [], "onnxruntime": []}
        for _ in range(args.reps):
            for runtime, fn in (("torch", run_torch), ("torch-unfolded", run_unfolded), ("onnxruntime", run_ort)):
                t = time.perf_counter()
                fn()
                times[runtime].append(time.perf_counter() - t)
        med = {k: statistics.median(v) for k, v in times.items()}
        print(f"{name} {args.model} (B {B}, {FINAL_DIM[0]}x{FINAL_DIM[1]}, grid {config.xbound}): "
              f"ONNX {len(data) / 1e6:.1f} MB, exported in {export_s:.0f} s; forward torch {med['torch']:.3f} s "
              f"(min {min(times['torch']):.3f}; unfolded {med['torch-unfolded']:.3f}), "
              f"onnxruntime {med['onnxruntime']:.3f} s "
              f"(min {min(times['onnxruntime']):.3f}); onnxruntime / torch = {med['onnxruntime'] / med['torch']:.2f}; "
              f"max |diff| / max |logit| = {err:.1e}")


if __name__ == "__main__":
    main()
