"""Samples -> batches: stacking, the samples that failed to load, and the move to the device."""

from __future__ import annotations

import json

import numpy as np

from laptnet_cli.errors import LaptnetError

#: ImageNet statistics, what ImageNet-pretrained trunks expect (RGB order).
IMAGENET_MEAN = (0.485, 0.456, 0.406)


IMAGENET_STD = (0.229, 0.224, 0.225)


def normalise_images(images):
    """uint8 (..., 3, fH, fW) on any device -> float32 normalised by the ImageNet mean and std."""
    import torch

    mean = torch.tensor(IMAGENET_MEAN, device=images.device).view(3, 1, 1)
    std = torch.tensor(IMAGENET_STD, device=images.device).view(3, 1, 1)
    out = images.to(torch.float32, copy=True)  # always a new tensor: the steps below run in place on it
    return out.div_(255.0).sub_(mean).div_(std)


def collate(samples: list) -> dict:
    """Stack a list of :meth:`SampleReader.read` dicts into torch tensors with a batch axis B. The
    LiDAR points, of a different count per sample, are concatenated instead: ``points`` (P, F) and
    ``points_batch`` (P,) int64, the sample of each point."""
    import torch

    out = {key: torch.from_numpy(np.stack([s[key] for s in samples])) for key in samples[0] if key != "points"}
    if "points" in samples[0]:
        out["points"] = torch.from_numpy(np.concatenate([s["points"] for s in samples]))  # (P, F)
        out["points_batch"] = torch.from_numpy(
            np.repeat(np.arange(len(samples), dtype=np.int64), [len(s["points"]) for s in samples])
        )  # (P,)
    return out


def collate_eval(samples: list) -> dict:
    """:func:`collate` of the samples of :class:`EvalSamples` that loaded. Runs in loader workers, so
    it never raises: a failed sample makes the batch ``{"error": message}`` (stop) or is listed in
    ``"skipped"`` (JSON text of ``[{"index", "sample_token", "reason"}]``); with every sample of the
    batch skipped the batch holds ``"skipped"`` alone."""

    errors = [s["error"] for s in samples if "error" in s]
    if errors:
        return {"error": errors[0]}
    good = [s for s in samples if "skipped" not in s]
    batch = collate(good) if good else {}
    skipped = [{"index": int(s["index"]), "sample_token": s["sample_token"], "reason": s["skipped"]}
               for s in samples if "skipped" in s]
    if skipped:
        batch["skipped"] = json.dumps(skipped)
    return batch


def batch_problems(batch: dict) -> list:
    """Take the loader's notes out of a batch: raise LaptnetError for ``"error"``, return (and remove)
    the ``"skipped"`` list (empty when none)."""

    if "error" in batch:
        raise LaptnetError(batch["error"])
    return json.loads(batch.pop("skipped")) if "skipped" in batch else []


def to_device(batch: dict, device, channels_last: bool) -> dict:
    """Move a collated batch; images become normalised float32 (B, N, 3, fH, fW) on the device."""
    import torch

    from laptnet_cli.batches.collate import normalise_images

    non_blocking = device.type == "cuda"
    out = {k: v.to(device, non_blocking=non_blocking) for k, v in batch.items()}
    if "images" not in out:  # the LiDAR-only model reads no image
        return out
    images = normalise_images(out["images"])  # (B, N, 3, fH, fW) float32
    if channels_last:
        b, n = images.shape[:2]
        images = images.flatten(0, 1).contiguous(memory_format=torch.channels_last).unflatten(0, (b, n))
    out["images"] = images
    return out
