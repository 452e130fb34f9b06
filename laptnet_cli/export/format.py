"""The JSON sidecar of an exported model (``FILE.json`` beside FILE): what a user needs to feed it.

{"format": "laptnet-export", "format_version": 1, "tool_version", "file", "sha256", "runtime": "onnx" |
"torchscript", "opset" (ONNX; null for TorchScript), "model", "model_config", "checkpoint", "step", "classes",
"grid": {"xbound", "ybound", "zbound"}, "preprocessing" (spec §4, the checkpoint's), "normalisation"
({"mean", "std"}: images are RGB / 255 minus mean over std), "downsample" (the depth factors), "lidar"
(the depth maps' LiDAR settings), "points" (the point models' sweeps and pillar cap; null for the others),
"inputs": [{"name", "dtype", "shape"}] in the graph's order (strings are dynamic axes), "outputs"}.
"""

from __future__ import annotations

import hashlib
import json

from laptnet_cli.batches.collate import IMAGENET_MEAN, IMAGENET_STD
from laptnet_cli.export.graph import OUTPUT, input_specs
from laptnet_cli.model.lift import grid_size

FORMAT = "laptnet-export"
FORMAT_VERSION = 1


def sidecar(ckpt: dict, mcfg, preprocessing, checkpoint_path, file_name: str, data: bytes, runtime: str,
            opset: int | None) -> dict:
    """The sidecar's dict for the exported bytes ``data`` of checkpoint ``ckpt``."""
    from laptnet_cli import __version__

    H, W = grid_size(mcfg.xbound), grid_size(mcfg.ybound)
    return {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "tool_version": __version__,
        "file": file_name,
        "sha256": hashlib.sha256(data).hexdigest(),
        "runtime": runtime,
        "opset": opset,
        "model": mcfg.model,
        "model_config": mcfg.to_dict(),
        "checkpoint": str(checkpoint_path),
        "step": int(ckpt["step"]),
        "classes": list(ckpt["classes"]),
        "grid": {"xbound": [float(v) for v in mcfg.xbound], "ybound": [float(v) for v in mcfg.ybound],
                 "zbound": [float(v) for v in mcfg.zbound]},
        "preprocessing": preprocessing.to_dict(),
        "normalisation": {"mean": list(IMAGENET_MEAN), "std": list(IMAGENET_STD),
                          "rule": "images float32 = (RGB uint8 / 255 - mean) / std, per channel"},
        "downsample": [int(d) for d in mcfg.factors] if "depth" in mcfg.reads else [],
        "lidar": ckpt.get("lidar"),
        "points": mcfg.lidar,
        "inputs": input_specs(mcfg, preprocessing.final_dim),
        "outputs": [{"name": OUTPUT, "dtype": "float32", "shape": ["B", int(mcfg.n_classes), H, W]}],
    }


def sidecar_bytes(record: dict) -> bytes:
    return (json.dumps(record, indent=2) + "\n").encode()
