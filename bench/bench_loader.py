"""Benchmark: training-sample loading (six JPEGs + depth maps + frames + GT) in samples/s.

Measures only, asserts nothing. Builds a small synthetic dataset at the nuScenes image size
(1600 x 900), runs gen-gt and precompute-depth on it, then times, in one process:

- ``pil-full`` (baseline, the Lift-Splat-Shoot loader's way): PIL decodes every JPEG at full size,
  then ``resize`` + ``crop`` to 128 x 352;
- ``cv2-full``: cv2 decodes at full size, then the shared preprocessing;
- ``laptnet``: ``SampleReader.read`` as training uses it (libjpeg's reduced decode at 1/4, then the
  shared preprocessing; plus depth maps, frames and the GT grid of the sample).

The image-only rows isolate the decode; the last row is the whole sample. Needs Pillow (in the
``test`` extra). Usage: ``python bench/bench_loader.py [--samples 8] [--repeat 3]``.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--samples", type=int, default=8, help="samples in the synthetic dataset")
    parser.add_argument("--repeat", type=int, default=3, help="passes over the samples per method (best kept)")
    args = parser.parse_args()

    import cv2
    from PIL import Image

    from laptnet_cli.batches.reader import SampleReader
    from laptnet_cli.conventions import CAMERA_CHANNELS, GridConfig
    from laptnet_cli.depth.stage import precompute_depth
    from laptnet_cli.gt.stage import generate_gt
    from laptnet_cli.nuscenes import NuScenesDataset
    from laptnet_cli.nuscenes.images import load_image, reduced_decode_factor
    from laptnet_cli.synth import generate_dataset

    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp) / "data"
        print(f"generating {args.samples} synthetic samples at 1600 x 900 ...", flush=True)
        generate_dataset(
            root, scenes=1, samples_per_scene=args.samples, image_size=(1600, 900), progress=False, workers=2
        )
        generate_gt(root, "v1.0-synth", Path(tmp) / "gt", grid=GridConfig(), progress=False, workers=1)
        precompute_depth(root, "v1.0-synth", Path(tmp) / "depth", progress=False, workers=1)
        dataset = NuScenesDataset(root, "v1.0-synth")
        from laptnet_cli.depth.format import DepthMaps

        depth = DepthMaps.open(Path(tmp) / "depth")
        prep = depth.preprocessing
        tokens = [s.token for s in dataset.samples()]
        paths = [[dataset.dataroot / dataset.channel_data(t, c).filename for c in CAMERA_CHANNELS] for t in tokens]
        reader = SampleReader(
            dataset, Path(tmp) / "gt", Path(tmp) / "depth", ("vehicle", "drivable_area"), (16,), prep, GridConfig()
        )
        x0, y0, x1, y1 = prep.crop

        def pil_full(sample_paths):
            out = []
            for p in sample_paths:
                img = Image.open(p).convert("RGB").resize(prep.resized_size, Image.BILINEAR).crop((x0, y0, x1, y1))
                out.append(np.asarray(img))
            return out

        def cv2_full(sample_paths):
            return [load_image(p, prep, factor=1) for p in sample_paths]

        def reduced(sample_paths):
            return [load_image(p, prep) for p in sample_paths]

        def whole(token):
            return reader.read(token)

        methods = [
            ("pil-full (baseline)", lambda i: pil_full(paths[i])),
            ("cv2-full", lambda i: cv2_full(paths[i])),
            (f"reduced decode 1/{reduced_decode_factor(prep)}", lambda i: reduced(paths[i])),
            ("laptnet SampleReader.read (whole sample)", lambda i: whole(tokens[i])),
        ]
        results = {}
        for name, fn in methods:
            fn(0)  # warm caches (shard reads, imports)
            best = float("inf")
            for _ in range(args.repeat):
                t0 = time.perf_counter()
                for i in range(len(tokens)):
                    fn(i)
                best = min(best, time.perf_counter() - t0)
            results[name] = len(tokens) / best
        base = results["pil-full (baseline)"]
        print(f"\n{'method':44s} {'samples/s':>10s} {'ms/sample':>10s} {'x baseline':>11s}")
        for name, rate in results.items():
            print(f"{name:44s} {rate:10.1f} {1000 / rate:10.1f} {rate / base:11.2f}")
        print(
            f"(six 1600 x 900 JPEGs per sample, to {prep.final_dim[0]} x {prep.final_dim[1]}; one process, "
            f"cv2 threads {cv2.getNumThreads()})"
        )


if __name__ == "__main__":
    main()
