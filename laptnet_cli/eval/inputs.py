"""What ``laptnet eval`` works on, checked before any sample is read: its options, and the checkpoints,
GT, depth and samples they name; the condition rows shared with ``laptnet score``."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from laptnet_cli.errors import LaptnetError


@dataclass
class EvalOptions:
    """What ``laptnet eval`` is asked to do, its defaults written here once (``laptnet eval``'s options take
    theirs from this class; :func:`laptnet_cli.eval.stage.evaluate` runs it). The module imports no numpy
    at the top, so that cli.py can read the defaults cheaply.

    ``on_error="skip"``: a sample whose images cannot be read is left out of every row (and of the
    predictions) and listed in the report's ``skipped``; the default stops with its error."""

    checkpoints: list
    dataroot: Path
    version: str
    gt_dir: Path
    depth_dir: Path | None = None  # lss / pointpillars checkpoints need none
    split: str = "val"
    conditions: tuple = ("all",)
    batch_size: int = 4
    workers: int | None = None
    device: str = "auto"
    precision: str = "auto"
    report: Path | None = None
    csv_path: Path | None = None
    save_predictions: Path | None = None
    distance_bands: str | None = None
    progress: bool = True
    on_error: str = "stop"
    overwrite: bool = False
    threads: int | None = None  # intra-op CPU threads; None: the cores the loader workers leave
    thresholds: str | None = None  # --thresholds (the sweep; parsed into EvalInputs.thresholds)
    probabilities: bool = False  # --save-predictions stores q (u8-probability-row-major), not bits
    min_visibility: tuple = (0,)  # --min-visibility K per row set: box cells below K left out (eval/protocols.py)
    fold_bn: bool = True  # --fold-bn: BatchNorm folded into the convs before it (model/fold.py)
    drop_cameras: tuple = ()  # --drop-cameras values ("CAM_FRONT,CAM_BACK", "none"); () : none dropped
    runtime: str = "torch"  # or "onnxruntime" (laptnet_cli.export.runtime)


@dataclass
class EvalInputs:
    """The checked inputs: ``samples`` are those evaluated (in at least one condition), ``member`` their
    bool (samples, conditions) rows, ``skipped`` the samples left out so far (``--on-error skip``)."""

    inputs: tuple  # (option, path) of every input, for the write rule (spec §8)
    ckpts: list  # (Path, checkpoint dict)
    gt: object
    depth: object
    dataset: object
    conditions: list
    bands: list
    samples: list
    member: np.ndarray  # noqa: F821 (numpy is imported where it is used)
    skipped: list
    thresholds: list = ()  # the sweep's thresholds, increasing (eval/thresholds.py)
    min_visibility: list = (0,)  # the --min-visibility values, one set of rows each (eval/protocols.py)
    drop_cameras: list = ((),)  # the --drop-cameras sets (tuples of channels, () for none), one pass each


def check_conditions(conditions) -> list:
    """``--condition`` words, lower-cased; an unknown form or a duplicate is refused."""
    from laptnet_cli.conditions import matches_condition

    conditions = [c.strip().lower() for c in (conditions or ["all"])]
    for c in conditions:
        matches_condition("", c)  # validates the word
    if len(set(conditions)) != len(conditions):
        raise LaptnetError(f"--condition: duplicate in {', '.join(conditions)}")
    return conditions


def condition_members(samples, conditions):
    """bool (samples, conditions): whether each sample's scene matches each condition (spec §5)."""
    import numpy as np

    from laptnet_cli.conditions import matches_condition

    return np.array([[matches_condition(s.scene_description, c) for c in conditions] for s in samples],
                    bool).reshape(len(samples), len(conditions))


def checkpoint_file(path, console=None) -> Path:
    """A ``--checkpoint``: a checkpoint file as given, or a training run folder (RUN/), whose best.pt
    is used (said in one line to ``console``)."""
    from laptnet_cli.run_folder import RunFolder

    path = Path(path)
    if not path.is_dir():
        return path
    folder = RunFolder(path)
    if not folder.looks_like_run():
        raise LaptnetError(f"--checkpoint: {path} is a folder, not a checkpoint file or a training run folder")
    if not folder.best.is_file():
        raise LaptnetError(f"--checkpoint: {path} is a training run folder without {folder.BEST} yet (no checkpoint "
                           "written); give a checkpoint file")
    if console is not None:
        console.print(f"--checkpoint {path}: a run folder; using {folder.best}", markup=False, highlight=False,
                      soft_wrap=True)
    return folder.best


def open_inputs(opts: EvalOptions, console) -> EvalInputs:
    """Check the options and open the inputs (one-line LaptnetError for anything wrong); the outputs are
    checked against the write rule here too, before anything is read."""
    from laptnet_cli.batches.inputs import check_same_dataset, samples_with_depth
    from laptnet_cli.checkpoint import check_inputs_match, load_checkpoint
    from laptnet_cli.conventions import MODEL_READS
    from laptnet_cli.depth.format import DepthMaps
    from laptnet_cli.eval.format import check_report_files
    from laptnet_cli.eval.predictions import check_prediction_folder
    from laptnet_cli.eval.protocols import parse_drop_cameras, parse_min_visibility
    from laptnet_cli.eval.thresholds import parse_thresholds
    from laptnet_cli.gt.format import GroundTruth
    from laptnet_cli.regions import parse_bands
    from laptnet_cli.runtime import check_on_error, load_dataset

    check_on_error(opts.on_error)
    if not opts.checkpoints:
        raise LaptnetError("--checkpoint: at least one checkpoint is needed")
    opts.checkpoints = [checkpoint_file(p, console if opts.progress else None) for p in opts.checkpoints]
    from laptnet_cli.run_folder import checkpoint_run_input

    inputs = (("--dataroot", opts.dataroot), ("--gt", opts.gt_dir), ("--depth", opts.depth_dir),
              *(checkpoint_run_input(p) for p in opts.checkpoints))
    if opts.save_predictions is not None:
        check_prediction_folder(opts.save_predictions, len(opts.checkpoints), inputs, opts.overwrite)
    check_report_files(opts.report, opts.csv_path, (*inputs, ("--save-predictions", opts.save_predictions)))
    if isinstance(opts.batch_size, bool) or int(opts.batch_size) < 1:
        raise LaptnetError(f"--batch-size: must be >= 1, got {opts.batch_size}")
    conditions = check_conditions(opts.conditions)
    bands = parse_bands(opts.distance_bands)
    thresholds = parse_thresholds(opts.thresholds)
    if opts.probabilities and opts.save_predictions is None:
        raise LaptnetError("--probabilities: stores the probabilities of --save-predictions; give --save-predictions")
    min_visibility = parse_min_visibility(opts.min_visibility)
    drop_cameras = parse_drop_cameras(opts.drop_cameras)
    if opts.save_predictions is not None and len(drop_cameras) > 1:
        raise LaptnetError(f"--save-predictions: saves one set of predictions, but --drop-cameras gives "
                           f"{len(drop_cameras)}; give one --drop-cameras value (or none) with it")
    ckpts = [(Path(p), load_checkpoint(p)) for p in opts.checkpoints]
    gt = GroundTruth.open(opts.gt_dir)
    if any(min_visibility):
        gt.require_visibility("--min-visibility")
    depth = DepthMaps.open(opts.depth_dir) if opts.depth_dir is not None else None  # lss / pointpillars need none
    if depth is not None:
        check_same_dataset(gt, depth)
    for path, ckpt in ckpts:
        check_inputs_match(ckpt, str(path), gt, depth)
    first = ckpts[0][1]
    for path, ckpt in ckpts[1:]:
        if ckpt["grid"] != first["grid"]:
            raise LaptnetError(f"{path}: grid differs from {ckpts[0][0]}'s; evaluate them separately")
    cameras = [(path, ckpt) for path, ckpt in ckpts if "images" in MODEL_READS[ckpt["model_config"]["model"]]]
    for path, ckpt in cameras[1:]:  # the image preprocessing matters to the models that read images
        if ckpt["preprocessing"] != cameras[0][1]["preprocessing"]:
            raise LaptnetError(f"{path}: image preprocessing differs from {cameras[0][0]}'s; evaluate them "
                               "separately")

    split, version = opts.split, opts.version
    dataset = load_dataset(opts.dataroot, version, console, opts.progress)
    samples = dataset.samples(None if split == "all" else [split])
    if not samples:
        raise LaptnetError(f"--split: split '{split}' of {version} holds no samples")
    gt.require([s.token for s in samples], f"samples of split '{split}'", what="ground truth")
    reads_depth = any("depth" in MODEL_READS[ckpt["model_config"]["model"]] for _, ckpt in ckpts)
    if reads_depth:
        kept, skipped = samples_with_depth(depth, [s.token for s in samples], opts.on_error,
                                           f"samples of split '{split}'")
    else:
        kept, skipped = [s.token for s in samples], []
    kept = set(kept)
    samples = [s for s in samples if s.token in kept]
    member = condition_members(samples, conditions)  # (S, R)
    evaluated = member.any(axis=1)
    samples = [s for s, keep in zip(samples, evaluated, strict=True) if keep]
    return EvalInputs(inputs, ckpts, gt, depth, dataset, conditions, bands, samples, member[evaluated], skipped,
                      thresholds, min_visibility, drop_cameras)
