"""Checkpoints (spec §7): weights plus everything needed to check and reuse them.

A checkpoint is a ``torch.save`` of a plain dict (tensors, numbers, strings, lists), so it loads
with ``weights_only=True`` (no code runs on load). It is written to a temporary name, fsynced and
renamed: a killed run leaves the previous checkpoint, never half of one.
"""

from __future__ import annotations

import io
from pathlib import Path

from laptnet_cli.errors import LaptnetError

FORMAT = "laptnet-checkpoint"
FORMAT_VERSION = 1


def save_checkpoint(path, payload: dict) -> None:
    """Write ``payload`` (plus format keys) atomically to ``path``."""
    import torch

    from laptnet_cli import __version__
    from laptnet_cli.shards import atomic_write_bytes

    buffer = io.BytesIO()
    torch.save({"format": FORMAT, "format_version": FORMAT_VERSION, "tool_version": __version__, **payload}, buffer)
    atomic_write_bytes(Path(path), buffer.getvalue())


def load_checkpoint(path) -> dict:
    """The dict of a checkpoint file; LaptnetError naming the file when it is missing or corrupt."""
    import pickle

    import torch

    path = Path(path)
    if not path.is_file():
        raise LaptnetError(f"{path}: no such checkpoint file")
    try:
        data = torch.load(path, map_location="cpu", weights_only=True)
    except (RuntimeError, EOFError, pickle.UnpicklingError, ValueError, OSError) as exc:
        reason = str(exc).splitlines()[0][:120] if str(exc) else type(exc).__name__
        raise LaptnetError(f"{path}: not a readable checkpoint (truncated or corrupt?): {reason}") from None
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise LaptnetError(
            f"{path}: not a laptnet checkpoint (format {data.get('format') if isinstance(data, dict) else None!r})"
        )
    if data.get("format_version") != FORMAT_VERSION:
        raise LaptnetError(f"{path}: unsupported checkpoint format_version {data.get('format_version')}")
    for key in ("model_config", "state_dict", "classes", "grid", "preprocessing", "downsample", "step"):
        if key not in data:
            raise LaptnetError(f"{path}: checkpoint lacks '{key}'")
    return data


def check_inputs_match(ckpt: dict, where: str, gt, depth) -> None:
    """Refuse GT or depth folders that disagree with a checkpoint, naming both values (spec §7).

    ``gt`` is a GroundTruth, ``depth`` a DepthMaps (opened without a preprocessing to compare).
    """
    from laptnet_cli.preprocessing import ImagePreprocessing

    grid = ckpt["grid"]
    for key in ("xbound", "ybound"):
        have = [float(v) for v in getattr(gt.grid, key)]
        want = [float(v) for v in grid[key]]
        if have != want:
            raise LaptnetError(f"{where}: grid {key} {want} differs from {gt.out / 'manifest.json'}'s {have}")
    missing = [c for c in ckpt["classes"] if c not in gt.classes]
    if missing:
        raise LaptnetError(
            f"{where}: classes {', '.join(ckpt['classes'])} but {gt.out / 'manifest.json'} has "
            f"{', '.join(gt.classes)} (missing {', '.join(missing)})"
        )
    rule, gt_rule = ckpt.get("raster_rule", "exact"), gt.manifest.get("raster_rule", "exact")
    if rule != gt_rule:
        raise LaptnetError(f"{where}: trained on '{rule}' labels but {gt.out / 'manifest.json'} has '{gt_rule}'")
    recorded = ImagePreprocessing.from_dict(ckpt["preprocessing"], where)
    recorded.ensure_same(depth.preprocessing, str(depth.out / "manifest.json"))
    have = [int(d) for d in depth.manifest["downsample"]]
    lacking = [int(d) for d in ckpt["downsample"] if int(d) not in have]
    if lacking:
        raise LaptnetError(
            f"{where}: needs depth maps at downsample {', '.join(map(str, ckpt['downsample']))} but "
            f"{depth.out / 'manifest.json'} has {', '.join(map(str, have))}"
        )
    lidar, depth_lidar = ckpt.get("lidar"), depth.manifest.get("lidar")
    if lidar is not None and depth_lidar is not None and lidar != depth_lidar:
        raise LaptnetError(
            f"{where}: trained with lidar settings {lidar} but {depth.out / 'manifest.json'} has {depth_lidar}"
        )


def model_from_checkpoint(ckpt: dict, device, channels_last: bool = True):
    """The model a checkpoint describes, with its weights, on ``device``, in eval mode (eval, viz)."""
    import torch

    from laptnet_cli.model import ModelConfig, build_model

    model = build_model(ModelConfig.from_dict(ckpt["model_config"]))
    model.load_state_dict(ckpt["state_dict"])
    model = model.to(device)
    if channels_last:
        model = model.to(memory_format=torch.channels_last)
    return model.eval()
