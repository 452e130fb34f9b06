"""The inputs of a model consumer (train, eval, coverage, viz), opened and cross-checked once:
GT and depth folders of the same dataset, the image preprocessing, the samples of each split."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from laptnet_cli.errors import LaptnetError
from laptnet_cli.shards import missing_samples


# --- inputs -----------------------------------------------------------------------------------------
@dataclass
class Inputs:
    """The opened and cross-checked inputs of a run."""

    dataset: object
    gt: object
    depth: object
    preprocessing: object
    train_tokens: list
    val_tokens: list
    shard_of: list
    skipped: list  # [{"sample_token", "reason", "split"}]: samples left out before training (--on-error skip)


def open_inputs(dataroot, version, gt_dir, depth_dir, cfg, console=None, progress=False) -> Inputs:
    """Open GT and depth (checksums verified), check they agree with each other, the config and
    the images; select the train and validation samples. ``cfg``: what of a run's configuration
    this reads (a TrainConfig: model, classes, downsample, final_dim, split, val_split, batch_size,
    on_error); batches/ does not import train/, whose config it is.

    ``depth_dir`` may be None for a model that reads no depth map (lss, pointpillars): the image
    preprocessing is then the LSS evaluation transform of the dataset's image size to
    ``cfg.final_dim`` (spec §4's default), the one precompute-depth would record."""
    from laptnet_cli.conventions import CAMERA_CHANNELS, MODEL_READS
    from laptnet_cli.depth.format import DepthMaps
    from laptnet_cli.frames import check_image_size
    from laptnet_cli.gt.format import GroundTruth
    from laptnet_cli.runtime import load_dataset

    reads = MODEL_READS[cfg.model]
    if depth_dir is None and "depth" in reads:
        raise LaptnetError(f"--depth: --model {cfg.model} lifts the image features at the pooled LiDAR depth; give "
                           "a precompute-depth output folder")
    gt = GroundTruth.open(gt_dir)
    depth = DepthMaps.open(depth_dir) if depth_dir is not None else None
    gt_where = Path(gt_dir) / "manifest.json"
    missing = [c for c in cfg.classes if c not in gt.classes]
    if missing:
        raise LaptnetError(f"--classes: {', '.join(missing)} not in {gt_where} (it has {', '.join(gt.classes)})")
    if depth is not None:
        depth_where = Path(depth_dir) / "manifest.json"
        have = [int(d) for d in depth.manifest["downsample"]]
        lacking = [d for d in cfg.downsample if d not in have]
        if lacking and "depth" in reads:
            raise LaptnetError(
                f"--downsample: {', '.join(map(str, lacking))} not in {depth_where} (it has "
                f"{', '.join(map(str, have))})"
            )
        check_same_dataset(gt, depth)
        final_dim = getattr(cfg, "final_dim", None)
        if final_dim is not None and tuple(final_dim) != tuple(depth.preprocessing.final_dim):
            raise LaptnetError(f"--final-dim: {list(final_dim)} but {depth_where} holds images preprocessed to "
                               f"{list(depth.preprocessing.final_dim)}; leave --final-dim out with --depth")
    gt_version = gt.manifest.get("dataset", {}).get("version")
    if gt_version != version:
        raise LaptnetError(f"--version: '{version}' but {gt_where} was made from '{gt_version}'")

    dataset = load_dataset(dataroot, version, console, progress and console is not None)
    preprocessing = depth.preprocessing if depth is not None else _preprocessing_without_depth(dataset, gt, cfg)
    skipped = []

    def tokens_of(split: str, role: str, option: str) -> list:
        known = dataset.split_names
        if split not in known:  # named by its own option: --split or --val-split
            raise LaptnetError(f"{option}: unknown split '{split}' for {version} (known: {', '.join(sorted(known))})")
        samples = dataset.samples([split])
        tokens = [s.token for s in samples]
        gt.require(tokens, f"{role} samples (split '{split}')", "run gen-gt with that split", what="ground truth")
        if depth is None or "depth" not in reads:  # the model reads no depth map: none is needed
            return tokens
        kept, left_out = samples_with_depth(depth, tokens, cfg.on_error, f"{role} samples (split '{split}')")
        skipped.extend({**entry, "split": split} for entry in left_out)
        return kept

    train_tokens = tokens_of(cfg.split, "training", "--split")
    if not train_tokens:
        raise LaptnetError(f"--split: split '{cfg.split}' of {version} holds no samples")
    if cfg.batch_size > len(train_tokens):  # one step would repeat samples within its batch
        raise LaptnetError(f"--batch-size: {cfg.batch_size} is larger than the {len(train_tokens)} training samples "
                           f"of split '{cfg.split}'; give at most {len(train_tokens)}")
    val_tokens = tokens_of(cfg.val_split, "validation", "--val-split") if cfg.val_split else []
    for token in train_tokens + val_tokens if "images" in reads else ():  # every camera the loader will read
        sample = dataset.sample(token)
        for channel in CAMERA_CHANNELS:
            check_image_size(dataset.channel_data(token, channel), sample, preprocessing.image_size)

    # Shard of each training sample in the GT folder: samples are visited shard by shard.
    position = {t: i for i, t in enumerate(gt.tokens)}
    bounds = np.cumsum([int(s["rows"]) for s in gt.manifest["shards"]])
    shard_of = [int(np.searchsorted(bounds, position[t], side="right")) for t in train_tokens]
    return Inputs(dataset, gt, depth, preprocessing, train_tokens, val_tokens, shard_of, skipped)


def _preprocessing_without_depth(dataset, gt, cfg):
    """The LSS evaluation transform of the dataset's camera image size (its first GT sample's
    CAM_FRONT) to ``cfg.final_dim`` (default 128 x 352): what a run without --depth preprocesses
    its images with, and records in its checkpoints."""
    from laptnet_cli.preprocessing import DEFAULT_FINAL_DIM, ImagePreprocessing

    final_dim = tuple(getattr(cfg, "final_dim", None) or DEFAULT_FINAL_DIM)
    camera = dataset.channel_data(gt.tokens[0], "CAM_FRONT")
    preprocessing = ImagePreprocessing.lss_eval((camera.width, camera.height), final_dim)
    preprocessing.check_factors((16,), "--final-dim")
    return preprocessing


def check_same_dataset(gt, depth) -> None:
    """GT and depth folders must come from one dataset (the same folder and version): maps of one
    dataset paired with the ground truth of another would train on nonsense without any error."""
    gt_where, depth_where = gt.out / "manifest.json", depth.out / "manifest.json"
    gt_set, depth_set = gt.manifest.get("dataset") or {}, depth.manifest.get("dataset") or {}
    if gt_set.get("version") != depth_set.get("version"):
        raise LaptnetError(f"{gt_where} is of dataset version '{gt_set.get('version')}' but {depth_where} of "
                           f"'{depth_set.get('version')}'")
    if gt_set.get("dataroot") != depth_set.get("dataroot"):
        raise LaptnetError(f"{gt_where} was made from the dataset {gt_set.get('dataroot')} but {depth_where} from "
                           f"{depth_set.get('dataroot')}; make both from one dataset")


def samples_with_depth(depth, tokens, on_error: str, what: str) -> tuple[list, list]:
    """``tokens`` that the depth folder has maps for, and the ``[{"sample_token", "reason"}]`` of those
    it lacks because precompute-depth skipped them (``--on-error skip`` there). With ``on_error``
    "stop" any missing sample is an error; with "skip" only a sample the depth folder never had is."""
    known = set(depth.tokens)
    absent = [t for t in tokens if t not in known]
    if not absent:
        return list(tokens), []
    where = depth.out / "manifest.json"
    reasons = {e.get("sample_token"): e.get("reason", "") for e in depth.manifest.get("skipped") or []
               if isinstance(e, dict)}
    never = [t for t in absent if t not in reasons]
    if never:
        raise missing_samples(where, "depth maps", never, len(tokens), what, "run precompute-depth with that split")
    if on_error != "skip":
        raise missing_samples(where, "depth maps", absent, len(tokens), what, detail=f": precompute-depth skipped "
                              f"them (e.g. {absent[0]}: {reasons[absent[0]]}); pass --on-error skip to go on without "
                              "them")
    left_out = [{"sample_token": t, "reason": f"no depth maps (skipped by precompute-depth: {reasons[t]})"}
                for t in absent]
    return [t for t in tokens if t in known], left_out
