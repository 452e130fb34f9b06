"""The ``laptnet`` command line: one thin function per subcommand.

Each function parses and validates its options, then calls a stage module. Stage modules raise
:class:`LaptnetError` for bad input; :func:`main` turns it into a one-line message and exit 2
(a traceback only with ``laptnet --debug ...``).
"""

from __future__ import annotations

import re
import sys
from pathlib import Path

import typer
from typer.core import TyperCommand, TyperGroup

from laptnet_cli import __version__
from laptnet_cli.conventions import DEFAULT_ZBOUND, RASTER_RULES
from laptnet_cli.errors import LaptnetError
from laptnet_cli.eval.inputs import EvalOptions
from laptnet_cli.runtime import ON_ERROR, default_workers
from laptnet_cli.train.config import ENCODERS, MODELS, PRECISIONS, TrainConfig


class _HelpFlagMixin:
    """``--help`` without a value placeholder (typer 0.29 shows ``<bool>`` for every flag)."""

    def get_help_option(self, ctx):
        option = super().get_help_option(ctx)
        if option is not None:
            option.metavar = ""
        return option


class LaptnetGroup(_HelpFlagMixin, TyperGroup):
    """The ``laptnet`` group."""


class LaptnetCommand(_HelpFlagMixin, TyperCommand):
    """A laptnet subcommand: its ``--help`` flag without a placeholder, and the old spellings of renamed
    options (:data:`OPTION_ALIASES`) read as the new ones, unlisted in ``--help``."""

    def parse_args(self, ctx, args):
        names = {name for param in self.params for name in (*param.opts, *param.secondary_opts)}
        spelled = []
        for k, arg in enumerate(args):
            if arg == "--":  # what follows are values, whatever they look like
                spelled += args[k:]
                break
            name, eq, value = arg.partition("=")
            new = OPTION_ALIASES.get(name)
            if new is not None and new in names and name not in names:
                arg = new + eq + value
            spelled.append(arg)
        return super().parse_args(ctx, spelled)

    def invoke(self, ctx):
        """Run the command, or with ``laptnet --print-config`` print its resolved options instead."""
        if not ctx.find_root().meta.get("laptnet_print_config"):
            return super().invoke(ctx)
        from laptnet_cli.experiment import config_text

        kinds = {"COMMANDLINE": "flag", "DEFAULT_MAP": "file", "ENVIRONMENT": "environment"}
        sources = {name: kinds.get(getattr(ctx.get_parameter_source(name), "name", ""), "default")
                   for name in ctx.params}
        later = {n: getattr(TRAIN_DEFAULTS, n) for n in ctx.params if hasattr(TRAIN_DEFAULTS, n)} \
            if ctx.info_name == "train" else {}
        typer.echo(config_text(ctx.info_name, ctx.params, sources, later))
        return None

    def collect_usage_pieces(self, ctx):
        """``laptnet verify [OPTIONS] OUT``: a required argument by its name, as --help's table shows it
        (typer 0.29 wraps it in braces: ``{OUT}``)."""
        pieces = super().collect_usage_pieces(ctx)
        return [p[1:-1] if p.startswith("{") and p.endswith("}") else p for p in pieces]


app = typer.Typer(
    name="laptnet",
    help="LiDAR-aided BEV semantic grids (LAPTNet) on nuScenes-format datasets.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    cls=LaptnetGroup,
)

def _version_callback(value: bool):
    if value:
        typer.echo(f"laptnet {__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    ctx: typer.Context,
    debug: bool = typer.Option(False, "--debug", help="Show full tracebacks instead of one-line errors."),
    version: bool = typer.Option(
        False, "--version", callback=_version_callback, is_eager=True, help="Print the version and exit."
    ),
    config: Path | None = typer.Option(None, "--config", metavar="FILE", help="An experiment's TOML file for every "
        "command, given before the command (laptnet --config exp.toml train): top-level keys (dataroot, gt, "
        "depth, ...) go to every command that has such an option, a [train] / [eval] / [gen-gt] ... table to "
        "that command; flags override the file (docs/config.md)."),
    print_config: bool = typer.Option(False, "--print-config", help="Print the options the command would run "
        "with (file, flags and defaults resolved) as a TOML table, and run nothing."),
):
    """LiDAR-aided BEV semantic grids (LAPTNet) on nuScenes-format datasets."""
    # --debug is acted on by main(), which must know it before any command runs.
    if config is not None:
        from laptnet_cli.experiment import read_experiment

        commands = {name: {p.name for p in cmd.params} for name, cmd in ctx.command.commands.items()}
        # the sub-command's context takes its table; relative paths in it are relative to the file's folder
        ctx.default_map = read_experiment(config, commands, PATH_OPTIONS)
    ctx.meta["laptnet_print_config"] = print_config


DATAROOT_OPT = typer.Option(..., "--dataroot", help="Root folder of the nuScenes-format dataset.")
VERSION_OPT = typer.Option(
    "v1.0-trainval", "--version", help="Table folder under DATAROOT (v1.0-mini, v1.0-trainval, or any other name)."
)
# Options every sharded stage (gen-gt, precompute-depth) takes, with one meaning.
SPLIT_OPT = typer.Option(
    None, "--split", help="Only the samples of this split: train, val, mini_train, ... or all (given twice: both). "
    "Default: all."
)


def _splits(split: list | None) -> list | None:
    """The splits a sharded stage selects: None (every sample) for none given or ``all``."""
    return None if not split or "all" in split else list(split)

WORKERS_OPT = typer.Option(None, "--workers", help="Worker processes. Default: the CPU cores available to this "
                                                   "process (its job allocation), at most 8.")
SHARD_INDEX_OPT = typer.Option(0, "--shard-index", help="This job's index in a job array (0-based).")
NUM_SHARDS_OPT = typer.Option(
    1, "--num-shards", help="Jobs in the array; this job does the shards i with i % num_shards == shard_index."
)
OVERWRITE_OPT = typer.Option(
    False, "--overwrite", help="Replace a finished run or one with other settings in --out (without it: resume "
    "the run); only a folder this command wrote, never another stage's output or a folder of other files."
)
ON_ERROR_HELP = ("What a sample with bad data does: stop (the run ends with its error) or skip (left out, and "
                 "listed with its reason")




# --- info -----------------------------------------------------------------------------------
@app.command()
def info(
    dataroot: Path = DATAROOT_OPT,
    version: str = VERSION_OPT,
    check_files: bool = typer.Option(
        True, "--check-files/--no-check-files", help="Look for missing image and LiDAR files of key frames."
    ),
    scenes: bool | None = typer.Option(
        None, "--scenes/--no-scenes", help="List every scene (name, split, samples, description). Default: only "
        "for a dataset of at most 40 scenes."
    ),
):
    """Summarise a dataset: scenes, samples, locations, splits, conditions, map layers, missing files."""
    from laptnet_cli.info import print_dataset_info

    print_dataset_info(dataroot, version, check_files=check_files, list_scenes=scenes)


# --- gen-gt ---------------------------------------------------------------------------------
@app.command("gen-gt")
def gen_gt(
    dataroot: Path = DATAROOT_OPT,
    version: str = VERSION_OPT,
    out: Path = typer.Option(..., "--out", help="Output folder for manifest.json and the part-* shards (created)."),
    split: list[str] | None = SPLIT_OPT,
    classes: list[str] | None = typer.Option(
        None, "--classes",
        help="Classes, repeatable or comma-separated: box classes vehicle, human, movable_object; the nuScenes "
        "detection classes car, truck, bus, trailer, construction_vehicle, pedestrian, motorcycle, bicycle, "
        "traffic_cone, barrier; any map polygon layer (drivable_area, walkway, ped_crossing, lane, ...); the line "
        "layers road_divider, lane_divider and divider (both); unions NAME=A+B+... of one kind "
        "(drivable_area=road_segment+lane); the preset bevfusion (BEVFusion's 6 map classes). Default: vehicle,"
        "human,movable_object,drivable_area,walkway. See docs/gen-gt.md.",
    ),
    line_width: float = typer.Option(
        1.0, "--line-width", help="Line layers (dividers), exact rule: a cell is set iff its centre is within "
        "W/2 of a line; W in metres. The field rule draws lines 2 px wide whatever W.",
    ),
    xbound: tuple[float, float, float] = typer.Option(
        (-50.0, 50.0, 0.5), "--xbound", help="Grid x (forward) range and cell size: MIN MAX STEP metres."
    ),
    ybound: tuple[float, float, float] = typer.Option(
        (-50.0, 50.0, 0.5), "--ybound", help="Grid y (left) range and cell size: MIN MAX STEP metres."
    ),
    min_visibility: int = typer.Option(
        0, "--min-visibility", help="Keep boxes whose visibility token is >= K (1-4; an empty token counts as 0)."
    ),
    fmt: str = typer.Option("parquet", "--format", help="Shard format: parquet or npz."),
    shard_size: int = typer.Option(1000, "--shard-size", help="Samples (rows) per shard."),
    raster_rule: str = typer.Option(
        "exact", "--raster-rule",
        help="exact: a cell is set iff its centre is covered (docs/spec.md §2). field: the labels of "
        "Lift-Splat-Shoot and most papers (corner sampling with cv2.fillPoly, maps as the devkit's get_map_mask), "
        "to compare with published IoUs; needs a grid centred on the ego. See docs/gen-gt.md.",
    ),
    workers: int | None = WORKERS_OPT,
    shard_index: int = SHARD_INDEX_OPT,
    num_shards: int = NUM_SHARDS_OPT,
    overwrite: bool = OVERWRITE_OPT,
):
    """Ground-truth BEV grids (boxes and map layers) for every sample, as Parquet or NPZ shards (docs/spec.md §3)."""
    from laptnet_cli.conventions import GridConfig
    from laptnet_cli.gt.stage import generate_gt

    names = None if not classes else [c.strip() for item in classes for c in item.split(",") if c.strip()]
    generate_gt(
        dataroot, version, out, splits=_splits(split), classes=names, grid=GridConfig(tuple(xbound), tuple(ybound)),
        min_visibility=min_visibility, fmt=fmt, shard_size=shard_size, workers=default_workers(workers),
        shard_index=shard_index, num_shards=num_shards, overwrite=overwrite, raster_rule=raster_rule,
        line_width=line_width,
    )


# --- precompute-depth -----------------------------------------------------------------------
@app.command("precompute-depth")
def precompute_depth(
    dataroot: Path = DATAROOT_OPT,
    version: str = VERSION_OPT,
    out: Path = typer.Option(..., "--out", help="Output folder for manifest.json and part-*.parquet (created)."),
    split: list[str] | None = SPLIT_OPT,
    downsample: list[int] = typer.Option(
        [16], "--downsample", help="Pooling factor d: maps of fH/d x fW/d (repeatable, e.g. 16 and 8)."
    ),
    nsweeps: int = typer.Option(
        1, "--nsweeps", help="LiDAR sweeps per sample: the key frame and the N-1 before it, motion compensated."
    ),
    min_distance: float = typer.Option(
        0.0, "--min-distance", help="Drop points closer than this (metres, Euclidean, in their LiDAR frame)."
    ),
    final_dim: tuple[int, int] = typer.Option(
        (128, 352), "--final-dim", help="Network input size fH fW after resize and crop (multiples of every factor)."
    ),
    resize: float | None = typer.Option(
        None, "--resize", help="Resize factor r. Default: the Lift-Splat-Shoot eval value max(fH/H, fW/W)."
    ),
    crop: tuple[int, int, int, int] | None = typer.Option(
        None, "--crop", help="Crop box x0 y0 x1 y1 in resized pixels. Default: the Lift-Splat-Shoot eval crop."
    ),
    workers: int | None = WORKERS_OPT,
    shard_size: int = typer.Option(1000, "--shard-size", help="Samples per shard (each gives six rows)."),
    shard_index: int = SHARD_INDEX_OPT,
    num_shards: int = NUM_SHARDS_OPT,
    overwrite: bool = OVERWRITE_OPT,
    on_error: str = typer.Option("stop", "--on-error", help=ON_ERROR_HELP + " in the manifest's 'skipped'): a "
                                 "missing or corrupt LiDAR file."),
):
    """Closest-point, min-pooled sparse depth maps per camera for every sample (docs/spec.md section 4)."""
    from laptnet_cli.depth import LidarSettings
    from laptnet_cli.depth.stage import precompute_depth as run

    run(
        dataroot, version, out, splits=_splits(split), factors=downsample,
        lidar=LidarSettings(nsweeps=nsweeps, min_distance=min_distance), final_dim=final_dim,
        resize=resize, crop=crop, workers=default_workers(workers), shard_size=shard_size, shard_index=shard_index,
        num_shards=num_shards, overwrite=overwrite, on_error=on_error,
    )


# --- train ----------------------------------------------------------------------------------
#: The defaults ``laptnet train --help`` states: TrainConfig's own (config.py), never retyped here.
TRAIN_DEFAULTS = TrainConfig()


def _train_default(name: str) -> str:
    """``Default 4.`` / ``Default -10 10.`` / ``Default vehicle,human.`` / ``Default on.``: a TrainConfig field's
    default as help text; :func:`tidy_options` appends it to every train option that TrainConfig resolves
    (the one way --help states a default resolved later; typer shows the others as ``[default: X]``)."""
    value = getattr(TRAIN_DEFAULTS, name)
    if isinstance(value, bool):
        return f"Default {'on' if value else 'off'}."
    values = value if isinstance(value, tuple) else (value,)
    glue = "," if all(isinstance(v, str) for v in values) else " "
    return "Default " + glue.join(f"{v:g}" if isinstance(v, float) else str(v) for v in values) + "."


#: The help panels of ``laptnet train --help``.
DATA_PANEL, MODEL_PANEL, OPTIMISATION_PANEL = "Data", "Model", "Optimisation"
SCHEDULE_PANEL, HARDWARE_PANEL, RUN_PANEL = "Schedule", "Hardware", "Run"


@app.command()
def train(
    dataroot: Path | None = typer.Option(None, "--dataroot", rich_help_panel=DATA_PANEL,
        help=DATAROOT_OPT.help + " Default: when resuming, the run's (RUN/config.json); else needed."),
    version: str | None = typer.Option(None, "--version", rich_help_panel=DATA_PANEL,
        help=VERSION_OPT.help + f" Default: {VERSION_OPT.default}; when resuming, the run's."),
    gt: Path | None = typer.Option(None, "--gt", rich_help_panel=DATA_PANEL,
        help="A gen-gt output folder (its manifest.json; checksums are verified). Default: when resuming, the "
        "run's; else needed."),
    depth: Path | None = typer.Option(None, "--depth", rich_help_panel=DATA_PANEL,
        help="A precompute-depth output folder made with the same dataset: the pooled LiDAR depth and the image "
        "preprocessing. Needed by laptnet and laptnet-pp; lss and pointpillars train without it (images "
        "preprocessed to --final-dim). When resuming: the run's."),
    final_dim: tuple[int, int] | None = typer.Option(None, "--final-dim", rich_help_panel=DATA_PANEL,
        metavar="FH FW", help="Without --depth: the network's image size (the LSS evaluation crop of the dataset's "
        "images). With --depth it is the depth folder's. Default 128 352."),
    model: str | None = typer.Option(None, "--model", rich_help_panel=MODEL_PANEL,
        metavar="MODEL",
        help="laptnet (LiDAR-aided lift), lss (Lift-Splat-Shoot baseline, camera only), laptnet-pp (LAPTNet plus a "
        "PointPillars branch of the LiDAR points) or pointpillars (the LiDAR points alone: no image is read)."),
    frustum: str | None = typer.Option(None, "--frustum", rich_help_panel=MODEL_PANEL, metavar="[lss|centres]",
        help="lss only: where the frustum's rays cross the image: lss (LSS's own linspace(0, W'-1, w) pixels, as "
        "published) or centres (the feature-cell centres, LAPTNet's rays). Default lss."),
    frames: str | None = typer.Option(None, "--frames", rich_help_panel=MODEL_PANEL, metavar="[laptnet|lss]",
        help="lss only: how cameras are placed in the grid: laptnet (spec §6: the camera-time ego pose, the grid's "
        "heading-only frame) or lss (the calibrated sensor alone, Lift-Splat-Shoot's; an imported LSS model "
        "has it, docs/import.md). Default laptnet."),
    trunk_style: str | None = typer.Option(None, "--trunk-style", rich_help_panel=MODEL_PANEL,
        metavar="[torchvision|lss]",
        help="efficientnet-b0 only: the trunk's numerics and weight names: torchvision (its EfficientNet-B0) or lss "
        "(efficientnet-pytorch's, as Lift-Splat-Shoot runs it: static TF padding, BN eps 1e-3). "
        "Default torchvision."),
    fusion: str | None = typer.Option(None, "--fusion", rich_help_panel=MODEL_PANEL, metavar="[add|concat]",
        help="laptnet-pp only: how the camera and pillar BEV maps join: add (the authors') or concat (doubles the "
        "decoder's input channels). Default add."),
    nsweeps: int | None = typer.Option(None, "--nsweeps", rich_help_panel=MODEL_PANEL,
        help="laptnet-pp and pointpillars: LiDAR sweeps per sample, the key frame and the N-1 before it, moved "
        "into the grid frame (precompute-depth's rule). Default 1."),
    min_distance: float | None = typer.Option(None, "--min-distance", rich_help_panel=MODEL_PANEL,
        help="laptnet-pp and pointpillars: drop points nearer the LiDAR than this, metres. Default 0."),
    max_points: int | None = typer.Option(None, "--max-points", rich_help_panel=MODEL_PANEL,
        help="laptnet-pp and pointpillars: points kept per pillar (one pillar per grid cell; the first N in the "
        "sweeps' order, key frame first). Default 32, the PointPillars paper's."),
    point_features: str | None = typer.Option(None, "--point-features", rich_help_panel=MODEL_PANEL,
        metavar="[xyzit|xyzi]",
        help="laptnet-pp and pointpillars: what each LiDAR point carries into the pillar encoder: xyzit (x, y, z, "
        "intensity and its sweep's time lag in seconds, the nuScenes devkit's: 0 for the key frame, more for older "
        "sweeps; mmdet3d's and BEVFusion's) or xyzi (no time lag; what a run trained before this option has). "
        "Default xyzit. When resuming: the run's."),
    encoder: str | None = typer.Option(None, "--encoder", rich_help_panel=MODEL_PANEL,
        help="Image trunk: efficientnet-b0 (the paper's) or "
        "resnet18."),
    classes: list[str] | None = typer.Option(
        None, "--classes", rich_help_panel=DATA_PANEL,
        help="Class to predict (repeatable or comma-separated; one output channel each, all in one model); "
        "--classes vehicle alone is the paper's setting."
    ),
    downsample: list[int] | None = typer.Option(
        None, "--downsample", rich_help_panel=MODEL_PANEL,
        help="Feature factor(s) d with depth maps in --depth; 16 and 8 sum two BEV maps "
            "(multi-scale)."
    ),
    batch_size: int | None = typer.Option(None, "--batch-size", rich_help_panel=OPTIMISATION_PANEL,
        help="Samples (of six images) per step and rank."),
    lr: float | None = typer.Option(None, "--lr", rich_help_panel=OPTIMISATION_PANEL,
        help="Adam learning rate."),
    lr_schedule: str | None = typer.Option(None, "--lr-schedule", rich_help_panel=OPTIMISATION_PANEL,
        metavar="[constant|cosine]",
        help="constant (--lr at every step, the LSS recipe) or cosine (a linear warm-up over the first 5 % of the "
        "steps, then a half cosine down to near 0 at the last step). The schedule spans --steps/--epochs; resuming "
        "with more steps stretches it."),
    weight_decay: float | None = typer.Option(None, "--weight-decay", rich_help_panel=OPTIMISATION_PANEL,
        help="Adam weight decay."),
    grad_clip: float | None = typer.Option(None, "--grad-clip", rich_help_panel=OPTIMISATION_PANEL,
        help="Gradient norm clip."),
    pos_weight: str | None = typer.Option(None, "--pos-weight", rich_help_panel=OPTIMISATION_PANEL,
        metavar="W|auto|CLASS=W,...",
        help="BCE positive-class weight: one number for every class (2.13 is the paper's), auto (per class "
        "sqrt((1 - p) / p) of the training split's positive fraction p, clamped to [1, 50], written into "
        "RUN/config.json), or per class, e.g. vehicle=2.13,drivable_area=1 (unnamed classes keep 2.13)."),
    loss: str | None = typer.Option(None, "--loss", rich_help_panel=OPTIMISATION_PANEL, metavar="[bce|focal]",
        help="bce (BCE with logits and --pos-weight) or focal (Lin et al.'s focal loss with --focal-gamma and "
        "--focal-alpha, as BEVFusion's map head)."),
    focal_gamma: float | None = typer.Option(None, "--focal-gamma", rich_help_panel=OPTIMISATION_PANEL,
        help="Focal loss focusing exponent gamma (0: alpha-weighted BCE)."),
    focal_alpha: float | None = typer.Option(None, "--focal-alpha", rich_help_panel=OPTIMISATION_PANEL,
        help="Focal loss weight alpha of the positive term, 1 - alpha of the negative."),
    bias_init: str | None = typer.Option(None, "--bias-init", rich_help_panel=OPTIMISATION_PANEL,
        metavar="[default|prior]",
        help="default (the output bias starts at 0) or prior (each class's output bias starts at log(p / (1 - p)) "
        "of its positive fraction p in the training split, as PON)."),
    accumulate: int | None = typer.Option(None, "--accumulate", rich_help_panel=OPTIMISATION_PANEL, metavar="N",
        help="N micro-batches of --batch-size per optimiser step (gradient accumulation: the mean gradient over "
        "N x batch-size samples; BatchNorm still sees batch-size samples at a time, docs/train.md)."),
    ncams: int | None = typer.Option(None, "--ncams", rich_help_panel=DATA_PANEL, metavar="K",
        help="Each training sample sees K of its cameras, drawn at random (seeded by --seed and the sample's "
        "place in the epoch order: the same after a resume), as LSS's Ncams=5. Validation and eval use all. "
        "Default: all."),
    channels: int | None = typer.Option(None, "--channels", rich_help_panel=MODEL_PANEL,
        help="Image feature channels C lifted to BEV."),
    encoder_width: int | None = typer.Option(None, "--encoder-width", rich_help_panel=MODEL_PANEL,
        help="Base width of the resnet18 trunk (64 = "
        "torchvision's)."),
    decoder_width: int | None = typer.Option(None, "--decoder-width", rich_help_panel=MODEL_PANEL,
        help="Base width of the ResNet-18 BEV "
        "decoder."),
    zbound: tuple[float, float] | None = typer.Option(None, "--zbound", rich_help_panel=MODEL_PANEL,
        help="Height range kept in the lift, MIN "
        "MAX metres."),
    seed: int | None = typer.Option(None, "--seed", rich_help_panel=OPTIMISATION_PANEL,
        help="Seed of the weights, the data order and the "
        "augmentations."),
    split: str | None = typer.Option(None, "--split", rich_help_panel=DATA_PANEL,
        help="Training split."),
    val_split: str | None = typer.Option(None, "--val-split", rich_help_panel=DATA_PANEL,
        help="Validation split (empty: none)."),
    steps: int | None = typer.Option(None, "--steps", rich_help_panel=SCHEDULE_PANEL,
        help="Optimiser steps in all (one of --steps/--epochs). Default: 1 epoch."),
    epochs: int | None = typer.Option(None, "--epochs", rich_help_panel=SCHEDULE_PANEL,
        help="Passes over the training split (one of --steps/--epochs)."),
    val_every: int | None = typer.Option(None, "--val-every", rich_help_panel=SCHEDULE_PANEL,
        help="Validate and checkpoint every N steps (and at "
        "the end)."),
    log_every: int | None = typer.Option(None, "--log-every", rich_help_panel=SCHEDULE_PANEL, help="Every N steps "
        "a loss line in RUN/metrics.jsonl and, when the output is not a terminal (a scheduler's log), one plain "
        "progress line (0: none)."),
    save_every: int | None = typer.Option(None, "--save-every", rich_help_panel=SCHEDULE_PANEL, help="Also keep the "
        "checkpoint of every N-th step as RUN/step-000500.pt (a checkpoint step: validated, as --val-every's; 0: "
        "none)."),
    precision: str | None = typer.Option(
        None, "--precision", rich_help_panel=HARDWARE_PANEL,
        help="auto (CPU: bf16 where it has AMX/AVX512-BF16, else fp32; CUDA: bf16 where "
        "supported, else fp16), fp32, bf16, fp16 (CUDA)."
    ),
    device: str | None = typer.Option(None, "--device", rich_help_panel=HARDWARE_PANEL,
        help="auto (CUDA when present), cpu, cuda or cuda:N (GPU N; under torchrun each rank takes its own)."),
    workers: int | None = typer.Option(None, "--workers", rich_help_panel=HARDWARE_PANEL,
        help="Data-loader processes (0: load in the training process). Default: on a CPU without native bf16 "
        "none up to 4 cores (a worker beside the step's threads makes both wait), then 1 per 8 cores, at most 2; "
        "on a GPU the cores of "
        "the job (at most 8)."),
    threads: int | None = typer.Option(None, "--threads", rich_help_panel=HARDWARE_PANEL,
        help="Intra-op CPU threads of the step. Default: the cores the loader workers leave (on a machine shared "
        "with other work fewer, e.g. 1, can be several times faster; docs/train.md)."),
    image_cache: int | None = typer.Option(None, "--image-cache", rich_help_panel=HARDWARE_PANEL, metavar="MIB",
        help="MiB of decoded, preprocessed camera images kept in memory after their first read, so later epochs "
        "skip JPEG decoding (the training and validation samples that fit; shared out among the loader processes; "
        "0: off). Results are the same either way."),
    augment: bool | None = typer.Option(
        None, "--augment/--no-augment", rich_help_panel=DATA_PANEL,
        help="Image flip and BEV rotation/flip augmentations."
    ),
    pretrained: Path | None = typer.Option(
        None, "--pretrained", rich_help_panel=MODEL_PANEL,
        help="Local torchvision ImageNet state dict for the trunk (efficientnet_b0 / "
            "resnet18 key names)."
    ),
    pretrained_partial: bool = typer.Option(
        False, "--pretrained-partial", rich_help_panel=MODEL_PANEL,
        help="Train on when the --pretrained file fits the trunk only in part "
            "(weights missing or of another shape; those stay random). Default: refuse such a file."
    ),
    out: Path = typer.Option(..., "--out", rich_help_panel=RUN_PANEL,
        help="Run folder: config.json, metrics.jsonl, last.pt, best.pt."),
    config: Path | None = typer.Option(None, "--config", rich_help_panel=RUN_PANEL,
        help="TOML file of these options (keys as option names); "
        "flags override it."),
    on_error: str | None = typer.Option(None, "--on-error", rich_help_panel=DATA_PANEL,
        help=ON_ERROR_HELP + " in RUN/skipped.jsonl): a "
        "corrupt or missing image; a training sample is replaced by the next of the epoch's order."),
    resume: bool = typer.Option(False, "--resume", rich_help_panel=RUN_PANEL,
        help="Continue the run in --out from its last.pt."),
    overwrite: bool = typer.Option(False, "--overwrite", rich_help_panel=RUN_PANEL,
        help="Replace a run already in --out (only a training "
                                   "run: never a folder of other files)."),
    tensorboard: bool | None = typer.Option(None, "--tensorboard/--no-tensorboard", rich_help_panel=RUN_PANEL,
        help="Also write TensorBoard event files in RUN/tb/: the loss, learning rate and samples/s of every log and "
        "checkpoint line, the validation IoU per class and its mean, and at each checkpoint viz's picture of two "
        "validation samples with that step's prediction (needs the extra laptnet[tensorboard])."),
):
    """Train LAPTNet, LSS, LAPT-PP or the LiDAR-only PointPillars model from GT and depth shards, the camera
    images and the LiDAR sweeps (docs/train.md)."""
    from laptnet_cli.train.loss import parse_pos_weight
    from laptnet_cli.train.stage import train as run

    names = None if not classes else [c.strip() for item in classes for c in item.split(",") if c.strip()]
    flags = dict(
        model=model, encoder=encoder, classes=names, downsample=downsample or None, steps=steps, epochs=epochs,
        batch_size=batch_size, lr=lr, lr_schedule=lr_schedule, weight_decay=weight_decay, grad_clip=grad_clip,
        pos_weight=parse_pos_weight(pos_weight) if pos_weight is not None else None, loss=loss,
        focal_gamma=focal_gamma, focal_alpha=focal_alpha, bias_init=bias_init, accumulate=accumulate, ncams=ncams,
        tensorboard=tensorboard,
        channels=channels, encoder_width=encoder_width, decoder_width=decoder_width, zbound=zbound,
        precision=precision, device=device, workers=workers, seed=seed, split=split, val_split=val_split,
        val_every=val_every, log_every=log_every, save_every=save_every, augment=augment,
        pretrained=str(pretrained) if pretrained else None, on_error=on_error,
        pretrained_partial=pretrained_partial or None, frustum=frustum, frames=frames, trunk_style=trunk_style,
        fusion=fusion, nsweeps=nsweeps, point_features=point_features,
        min_distance=min_distance, max_points=max_points, final_dim=final_dim, threads=threads,
        image_cache=image_cache,
    )
    run(dataroot, version, gt, depth, out, flags, config_file=config, resume=resume, overwrite=overwrite)


# --- eval -----------------------------------------------------------------------------------
THRESHOLDS_HELP = ("Also IoU at these probability thresholds, a list 0.35,0.4,0.45 or a range 0.35:0.65:0.05 (end "
                   "included), positive iff q >= floor(255 t + 0.5), and iou_max over them (BEVFusion's iou@max: "
                   "chosen on the evaluated split itself, not a held-out number; docs/eval.md).")
MIN_VISIBILITY_HELP = ("Leave out of IoU, for prediction and label alike, the cells of box classes that only boxes of "
                       "visibility below K (1-4) set: the ignore mask of CVT (K = 2) and simple_bev; repeatable, one "
                       "set of rows per K (0: no mask). Needs GT with visibility columns (gen-gt since issue 29). "
                       "Default: 0. gen-gt --min-visibility instead deletes such boxes (docs/eval.md).")


@app.command("eval")
def eval_(
    checkpoint: list[Path] = typer.Option(..., "--checkpoint", help="A checkpoint (RUN/best.pt); repeatable: one "
        "table row per model and condition."),
    dataroot: Path = DATAROOT_OPT,
    version: str = VERSION_OPT,
    gt: Path = typer.Option(..., "--gt", help="A gen-gt output folder with the checkpoint's grid and classes."),
    depth: Path | None = typer.Option(None, "--depth", help="A precompute-depth output folder with the "
        "checkpoint's preprocessing: needed for laptnet and laptnet-pp checkpoints (their depth maps); lss and "
        "pointpillars checkpoints evaluate without it."),
    split: str = typer.Option(EvalOptions.split, "--split", help="Split to evaluate (train, val, mini_val, ... or "
        "all)."),
    condition: list[str] | None = typer.Option(
        None, "--condition", help="Scene condition (repeatable): all, night, rain, day, dry, or any word of the "
        "scene descriptions (whole word, any case). Default: all."
    ),
    distance_bands: str | None = typer.Option(
        None, "--distance-bands", help="Also IoU per range band from the ego, e.g. 0,20,35,50 (metres)."
    ),
    batch_size: int = typer.Option(EvalOptions.batch_size, "--batch-size", help="Samples per forward pass."),
    workers: int | None = typer.Option(None, "--workers",
                                       help="Data-loader processes (0: in this process). Default: as train's (see "
                                       "laptnet train --help)."),
    device: str = typer.Option(EvalOptions.device, "--device", help="auto (CUDA when present), cpu, cuda or cuda:N."),
    fold_bn: bool = typer.Option(True, "--fold-bn/--no-fold-bn", help="Fold each BatchNorm into the convolution "
        "before it for inference (found from one forward pass, checked on the first batch: logits within 1e-4 x "
        "(1 + max |logit|) in fp32, 5e-2 in bf16/fp16); the IoU counts can differ only in cells whose logit is "
        "that close to 0 (docs/eval.md)."),
    threads: int | None = typer.Option(None, "--threads", help="Intra-op CPU threads. Default: the cores the "
        "loader workers leave."),
    precision: str = typer.Option(EvalOptions.precision, "--precision", help="auto (as train: bf16 where the CPU "
        "or GPU computes it natively), fp32, bf16, fp16."),
    report: Path | None = typer.Option(None, "--report", help="Write the JSON report (spec section 7) here."),
    csv_path: Path | None = typer.Option(None, "--csv", help="Write one CSV line per row and class here."),
    save_predictions: Path | None = typer.Option(
        None, "--save-predictions", help="Write the predicted grids in the GT format here (several checkpoints: "
            "one sub-folder each)."
    ),
    on_error: str = typer.Option(EvalOptions.on_error, "--on-error", help=ON_ERROR_HELP + " in the report's "
                                 "'skipped'): a corrupt or missing image; a skipped sample counts in no row."),
    overwrite: bool = typer.Option(EvalOptions.overwrite, "--overwrite", help="Replace the predictions of an "
                                   "earlier eval in --save-predictions (never a folder of another kind)."),
    thresholds: str | None = typer.Option(EvalOptions.thresholds, "--thresholds", help=THRESHOLDS_HELP),
    probabilities: bool = typer.Option(EvalOptions.probabilities, "--probabilities", help="--save-predictions "
        "stores per class the probability level q = floor(255 sigmoid(logit) + 0.5) as H*W uint8 bytes (127 at "
        "logit 0 exactly, so q >= 128 iff logit > 0), which score can threshold again, instead of the logit > 0 "
        "bits."),
    min_visibility: list[str] | None = typer.Option(None, "--min-visibility", help=MIN_VISIBILITY_HELP),
    drop_cameras: list[str] | None = typer.Option(None, "--drop-cameras", help="Evaluate as if these cameras had "
        "failed, e.g. CAM_FRONT,CAM_BACK: their images black and their depth maps empty (LiDAR points untouched); "
        "repeatable, one pass and set of rows per value ('none': no camera dropped). Default: none."),
    runtime: str = typer.Option("torch", "--runtime", metavar="[torch|onnxruntime]", help="What runs the forward: "
                                "torch, or onnxruntime on the CPU (fp32; the model exported in memory as laptnet "
                                "export does, 20 s or more per checkpoint, then about twice as fast on CPUs: "
                                "docs/export.md)."),
):
    """IoU per class of one or more checkpoints, by scene condition (and range band) (docs/eval.md)."""
    from laptnet_cli.eval.stage import evaluate

    evaluate(EvalOptions(
        checkpoint, dataroot, version, gt, depth, split=split, conditions=tuple(condition or EvalOptions.conditions),
        batch_size=batch_size, workers=workers, device=device, precision=precision, report=report, threads=threads,
        csv_path=csv_path, save_predictions=save_predictions, distance_bands=distance_bands, on_error=on_error,
        overwrite=overwrite, thresholds=thresholds, probabilities=probabilities,
        min_visibility=tuple(min_visibility or EvalOptions.min_visibility),
        drop_cameras=tuple(drop_cameras or EvalOptions.drop_cameras), fold_bn=fold_bn, runtime=runtime,
    ))


# --- score ----------------------------------------------------------------------------------
@app.command()
def score(
    gt: Path = typer.Option(..., "--gt", help="A gen-gt output folder: the ground truth."),
    pred: Path = typer.Option(..., "--pred", help="The grids to score, in the GT format: eval --save-predictions "
        "(laptnet-pred) or a GT folder of another rule (laptnet-gt)."),
    dataroot: Path = DATAROOT_OPT,
    version: str = VERSION_OPT,
    split: str = typer.Option("all", "--split", help="Only PRED's samples of this split (train, val, ... or all)."),
    condition: list[str] | None = typer.Option(None, "--condition", help="Scene condition (repeatable), as eval's. "
        "Default: all."),
    distance_bands: str | None = typer.Option(
        None, "--distance-bands", help="Also IoU per range band from the ego, e.g. 0,20,35,50 (metres)."
    ),
    report: Path | None = typer.Option(None, "--report", help="Write the JSON report (spec section 7) here."),
    csv_path: Path | None = typer.Option(None, "--csv", help="Write one CSV line per row and class here."),
    thresholds: str | None = typer.Option(None, "--thresholds", help=THRESHOLDS_HELP + " Needs a probability "
        "folder (eval --save-predictions DIR --probabilities)."),
    min_visibility: list[str] | None = typer.Option(None, "--min-visibility", help=MIN_VISIBILITY_HELP),
):
    """IoU per class of grids in the GT format against a GT folder, by scene condition (no model; docs/eval.md)."""
    from laptnet_cli.eval.score import score as run

    run(gt, pred, dataroot, version, split=split, conditions=condition or ["all"], distance_bands=distance_bands,
        report=report, csv_path=csv_path, thresholds=thresholds, min_visibility=tuple(min_visibility or (0,)))


# --- viz ------------------------------------------------------------------------------------
@app.command()
def viz(
    dataroot: Path | None = typer.Option(None, "--dataroot", help="Root folder of the dataset (for samples)."),
    version: str = VERSION_OPT,
    gt: Path | None = typer.Option(None, "--gt", help="A gen-gt output folder (for samples)."),
    depth: Path | None = typer.Option(None, "--depth", help="Overlay these pooled depth maps on the images."),
    checkpoint: list[Path] | None = typer.Option(None, "--checkpoint", help="Draw this model's prediction and "
        "per-class errors (repeatable: one row of panels per checkpoint, in the same picture)."),
    sample: list[str] | None = typer.Option(None, "--sample", help="Sample token to draw (repeatable)."),
    scene: str | None = typer.Option(None, "--scene", help="Draw every sample of this scene (e.g. scene-0001)."),
    split: str | None = typer.Option(None, "--split", help="Draw the samples of this split (train, val, ... or "
        "all), in dataset order; with --scene, that scene's samples of the split."),
    condition: str | None = typer.Option(None, "--condition", help="With --split/--scene: only scenes matching "
        "this condition (night, rain, day, dry, or any word of the scene descriptions; whole word, any case)."),
    limit: int | None = typer.Option(None, "--limit", help="With --split/--scene: only the first N samples."),
    run: Path | None = typer.Option(None, "--run", help="A training run folder: plot its metrics.jsonl instead."),
    out: Path | None = typer.Option(None, "--out", help="Folder for the PNG files: a new or empty folder, or one "
                                    "viz wrote (needed to draw samples). With --run, a PNG file. Default: "
                                    "RUN/metrics.png with --run."),
    device: str = typer.Option("auto", "--device", help="auto, cpu, cuda or cuda:N (for --checkpoint)."),
):
    """PNG pictures: cameras with depth, the BEV ground truth and prediction (forward up), or training curves."""
    from rich.console import Console

    from laptnet_cli import viz

    console = Console(stderr=True)
    if run is not None:
        console.print(f"wrote {viz.draw_metrics(run, out)}")
        return
    if dataroot is None or gt is None or out is None:
        raise LaptnetError("--dataroot, --gt and --out: needed to draw samples (or give --run RUN for training "
                           "curves)")
    for path in viz.draw_samples(dataroot, version, gt, out, depth, checkpoint or None, sample, scene, device,
                                      split=split, condition=condition, limit=limit):
        console.print(f"wrote {path}")


# --- coverage -------------------------------------------------------------------------------
@app.command()
def coverage(
    dataroot: Path = DATAROOT_OPT,
    version: str = VERSION_OPT,
    depth: Path = typer.Option(..., "--depth", help="A precompute-depth output folder (every factor in it is "
        "counted)."),
    gt: Path = typer.Option(..., "--gt", help="A gen-gt output folder of the same samples (its grid is used)."),
    out: Path = typer.Option(..., "--out", help="Output folder for manifest.json and the count shards (created)."),
    zbound: tuple[float, float] = typer.Option(DEFAULT_ZBOUND, "--zbound", help="Height range kept, MIN MAX metres "
        "(as in training)."),
    distance_bands: str = typer.Option("0,20,35,50", "--distance-bands", help="Range bands of the table, metres "
        "from the ego."),
    shard_size: int = typer.Option(1000, "--shard-size", help="Samples (rows) per shard."),
    workers: int | None = WORKERS_OPT,
    shard_index: int = SHARD_INDEX_OPT,
    num_shards: int = NUM_SHARDS_OPT,
    overwrite: bool = OVERWRITE_OPT,
    on_error: str = typer.Option("stop", "--on-error", help=ON_ERROR_HELP + " in the manifest's 'skipped'): a "
                                 "sample whose depth maps, ground truth or camera geometry cannot be read."),
):
    """Lifted feature cells per grid cell (spec section 6), and the fraction of GT cells they reach."""
    from laptnet_cli.coverage.stage import coverage as run

    run(dataroot, version, depth, gt, out, zbound=zbound, bands=distance_bands, shard_size=shard_size,
        workers=default_workers(workers), shard_index=shard_index, num_shards=num_shards, overwrite=overwrite,
        on_error=on_error)


# --- export ---------------------------------------------------------------------------------
@app.command("export")
def export_(
    checkpoint: Path = typer.Option(..., "--checkpoint", metavar="FILE", help="A checkpoint (RUN/best.pt) of any "
                                    "model: laptnet, laptnet-pp, lss, pointpillars."),
    fmt: str = typer.Option(..., "--format", metavar="[onnx|torchscript]", help="onnx (torch.onnx's exporter) or "
                            "torchscript (torch.jit.trace)."),
    out: Path = typer.Option(..., "--out", metavar="FILE", help="The model file to write (e.g. model.onnx); its JSON "
                             "sidecar goes beside it as FILE.json. A new file, or one laptnet export wrote."),
    opset: int = typer.Option(18, "--opset", help="ONNX operator set (18 is torch's own; lower ones are converted "
                              "by onnx where every operator allows it)."),
):
    """The checkpoint's model as one ONNX or TorchScript file with named inputs, the lift inside (docs/export.md)."""
    from laptnet_cli.export.stage import export as run

    model_path, sidecar_path = run(checkpoint, fmt, out, opset)
    typer.echo(f"wrote {model_path} ({model_path.stat().st_size / 1e6:.1f} MB) and {sidecar_path}", err=True)


# --- verify ---------------------------------------------------------------------------------
@app.command()
def verify(
    out: Path = typer.Argument(..., metavar="OUT", help="An output: a gen-gt, precompute-depth, coverage or "
                               "eval --save-predictions folder, a training run, a laptnet demo folder, an eval "
                               "report (--report JSON or --csv) or a checkpoint file."),
):
    """Check an output: shards, a run, a report's sums, each part of a demo folder (docs/verify.md).

    Exit status 1 if anything is wrong or still being written."""
    from rich.console import Console

    from laptnet_cli.verify import print_verification

    if not print_verification(out, Console(stderr=False, highlight=False)):
        raise typer.Exit(1)


# --- import-checkpoint ----------------------------------------------------------------------
@app.command("import-checkpoint")
def import_checkpoint(
    source: str = typer.Argument(..., metavar="SOURCE", help="Whose file it is: lss (a state dict saved by "
                                 "Lift-Splat-Shoot's train.py)."),
    file: Path = typer.Argument(..., metavar="FILE", help="The state dict (torch.save(model.state_dict())), read "
                                "with weights_only=True: no code in it runs."),
    out: Path = typer.Option(..., "--out", metavar="CKPT", help="The checkpoint file to write (spec section 7): "
                             "eval, viz and verify read it."),
    classes: list[str] | None = typer.Option(None, "--classes", help="The classes the model predicts, in its "
        "output order (repeatable or comma-separated). Default: vehicle (LSS's released model)."),
    image_size: str = typer.Option("1600x900", "--image-size", help="The camera image size the model was trained "
        "on, WIDTHxHEIGHT: its preprocessing is the LSS evaluation crop of it to the file's final_dim."),
    raster_rule: str = typer.Option("field", "--raster-rule", help="The labels the model was trained on: field "
        "(LSS's get_binimg, gen-gt --raster-rule field) or exact (spec section 2); eval scores it against GT of "
        "that rule."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace --out when it is a laptnet checkpoint "
                                   "(never another file)."),
):
    """Turn a Lift-Splat-Shoot state dict into a laptnet lss checkpoint, with LSS's trunk numerics and
    frames (docs/import.md)."""
    from rich.console import Console

    from laptnet_cli.imports.stage import import_checkpoint as run

    names = ["vehicle"] if not classes else [c.strip() for item in classes for c in item.split(",") if c.strip()]
    done = run(source, file, out, names, _parse_image_size(image_size), raster_rule, overwrite)
    m = done["model_config"]
    Console(stderr=True, highlight=False).print(
        f"{done['out']}: lss, trunk style lss, frames lss; grid x {m['xbound']} y {m['ybound']} z {m['zbound']}, "
        f"depth bins {m['depth_bins']}, final_dim {list(done['preprocessing'].final_dim)}, C={m['channels']}; "
        f"{done['weights']} tensors, {len(done['unused'])} unused (LSS's classifier head)", soft_wrap=True)


# --- demo -----------------------------------------------------------------------------------
@app.command()
def demo(
    out: Path = typer.Option(Path("demo"), "--out", help="Folder of every stage's output (fixed layout, "
        "docs/demo.md)."),
    size: str | None = typer.Option(None, "--size", metavar="[quick|full]", help="quick: 8 scenes of 6 samples, "
        "400 x 225 images, a 64 x 64 grid, 500 steps a model: about 4 minutes on 2 CPU cores without native bf16 "
        "(4 min 5 s measured from a fresh clone), about 3 with AMX. full: 8 x 10 samples, 800 x 450 images, "
        "128 x 128 cells, 800 steps: about 22 minutes without bf16 (22 min 11 s measured), about 9 with AMX. "
        "Default: quick (docs/demo.md)."),
    full: bool = typer.Option(False, "--full", help="The full size: --size full."),
    quick: bool = typer.Option(False, "--quick", help="The quick size, which is the default (--size quick); kept "
        "for commands written when the full size was the default."),
    seed: int = typer.Option(0, "--seed", help="Seed of the synthetic world and of training."),
    steps: int | None = typer.Option(None, "--steps", help="Training steps per model. Default: the size's budget "
        "(docs/demo.md)."),
    models: list[str] | None = typer.Option(None, "--models", metavar="MODEL[,MODEL...]",
        help="The models trained and compared, same budget each (repeatable or comma-separated): laptnet, lss, "
        "laptnet-pp, pointpillars. Default: laptnet,lss,pointpillars."),
):
    """The whole pipeline on the synthetic world: synth, gen-gt, precompute-depth, train LAPTNet, the camera-only
    LSS and the LiDAR-only PointPillars baselines, eval, viz. Stopped, the same command run again goes on
    (training from its last checkpoint, every 50 steps)."""
    from laptnet_cli.demo import DEFAULT_MODELS, run_demo

    said = {name for name, given in (("quick", quick), ("full", full)) if given}
    if size is not None:
        said.add(size)
    if len(said) > 1:
        raise LaptnetError(f"--size, --full, --quick: two sizes given ({' and '.join(sorted(said))}); give one")
    names = tuple(m.strip() for item in models for m in item.split(",") if m.strip()) if models else DEFAULT_MODELS
    run_demo(out, size=said.pop() if said else "quick", seed=seed, steps=steps, models=names)


# --- synth ----------------------------------------------------------------------------------
def _parse_image_size(text: str) -> tuple[int, int]:
    """'1600x900', '1600,900' or '1600 900' -> (1600, 900)."""
    parts = text.lower().replace("x", " ").replace(",", " ").split()
    try:
        width, height = (int(p) for p in parts)
    except ValueError:
        raise LaptnetError(f"--image-size: expected WIDTHxHEIGHT such as 1600x900, got '{text}'") from None
    return width, height


@app.command()
def synth(
    out: Path = typer.Option(..., "--out", help="Folder to write the dataset into (becomes its DATAROOT)."),
    version: str = typer.Option("v1.0-synth", "--version", help="Name of the table folder under DATAROOT."),
    seed: int = typer.Option(0, "--seed", help="Random seed; the same seed gives byte-identical files."),
    scenes: int = typer.Option(4, "--scenes", help="Number of scenes (20 s each in real nuScenes; here samples/2 s)."),
    samples_per_scene: int = typer.Option(8, "--samples-per-scene", help="Key frames per scene (2 Hz)."),
    image_size: str = typer.Option("1600x900", "--image-size", help="Camera image size WIDTHxHEIGHT (or 'W H')."),
    location: list[str] | None = typer.Option(
        None, "--location", help="Location(s) cycled over the scenes (repeatable). Default: all four real names."
    ),
    condition: list[str] | None = typer.Option(
        None, "--condition",
        help="Conditions cycled over the scenes: day, night, rain, night+rain (repeatable). Default: that cycle.",
    ),
    workers: int | None = WORKERS_OPT,
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace a dataset that laptnet synth wrote in --out "
                                   "(never a folder of other files)."),
):
    """Generate a synthetic nuScenes-format dataset (tables, maps, JPEGs, LiDAR) of a procedural town."""
    from rich.console import Console

    from laptnet_cli.synth import generate_dataset

    summary = generate_dataset(
        out, version=version, seed=seed, scenes=scenes, samples_per_scene=samples_per_scene,
        image_size=_parse_image_size(image_size), locations=location or None, conditions=condition or None,
        workers=workers, overwrite=overwrite, progress=True,
    )
    console = Console()
    console.print(
        f"[bold green]wrote[/] {summary['dataroot']} ({summary['version']}): {summary['scenes']} scenes, "
        f"{summary['samples']} samples, {summary['sample_data']} sample_data, {summary['annotations']} annotations, "
        f"{summary['files']} files, {summary['bytes'] / 1e6:.1f} MB in {summary['seconds']:.1f} s"
    )
    for scene in summary["scene_list"]:
        console.print(f"  {scene['name']} ({scene['split']}): {scene['description']}", markup=False, highlight=False)


# --- one help style and one spelling for every command ----------------------------------------
#: Renamed options: old spelling -> the one every command uses now. The old one still parses (scripts
#: written before keep working) but is not listed in --help (:class:`LaptnetCommand`).
OPTION_ALIASES = {"--class": "--classes"}
#: gt.format.SHARD_FORMATS' names (not imported here: it loads pyarrow; tests check they agree).
SHARD_FORMATS = ("parquet", "npz")
#: The values of options that take one of a few words: --help lists them as ``[a|b|c]``.
OPTION_CHOICES = {
    "--format": SHARD_FORMATS,
    "--raster-rule": RASTER_RULES,
    "--on-error": ON_ERROR,
    "--model": MODELS,
    "--encoder": ENCODERS,
    "--precision": PRECISIONS,
    "--device": ("auto", "cpu", "cuda", "cuda:N"),
}
#: The widest ``[a|b|c]`` placeholder; options with longer lists name their words in the help sentence.
CHOICES_WIDTH = 22
#: Value placeholders where the type alone says too little (a tuple's parts, what a name names).
OPTION_METAVARS = {
    "--xbound": "MIN MAX STEP", "--ybound": "MIN MAX STEP", "--zbound": "MIN MAX", "--final-dim": "FH FW",
    "--crop": "X0 Y0 X1 Y1", "--image-size": "WxH", "--distance-bands": "M,M,...", "--version": "VERSION",
    "--split": "SPLIT", "--val-split": "SPLIT", "--classes": "CLASS", "--condition": "CONDITION",
    "--sample": "TOKEN", "--scene": "SCENE", "--location": "LOCATION", "--downsample": "D",
    "--dataroot": "DIR", "--gt": "DIR", "--depth": "DIR", "--out": "DIR", "--pred": "DIR", "--run": "DIR",
    "--save-predictions": "DIR", "--report": "FILE", "--csv": "FILE", "--config": "FILE", "--pretrained": "FILE",
}
#: The placeholder of any other option, by its value type.
TYPE_METAVARS = {Path: "PATH", str: "TEXT", int: "INT", float: "FLOAT"}
#: Help sentences of the train and demo options that stated their default in prose: the same
#: sentence in the one style of every command ("Default: X." where the default is resolved later).
def _value_type(annotation):
    """``(base type, is_list)`` of an option's annotation: ``list[str] | None`` -> ``(str, True)``."""
    import types
    import typing

    args = typing.get_args(annotation)
    if typing.get_origin(annotation) in (typing.Union, types.UnionType):
        inner = [a for a in args if a is not type(None)]
        return _value_type(inner[0]) if len(inner) == 1 else (annotation, False)
    if typing.get_origin(annotation) is list:
        return args[0], True
    return annotation, False


def _shown_whole(text: str) -> str:
    """``text`` with its brackets escaped where rich's markup (typer's help renderer) would take them for a tag
    and drop them: ``a [train] / [eval] table`` printed as ``a  /  table``."""
    from rich.markup import escape
    from rich.text import Text

    return text if Text.from_markup(text).plain == text else escape(text)


def tidy_options(application: typer.Typer) -> None:
    """Give every option of every command the one help style: flags without a value placeholder, choice
    options their words (:data:`OPTION_CHOICES`), other values a placeholder (:data:`OPTION_METAVARS`,
    :data:`TYPE_METAVARS`), the new spelling of renamed options (:data:`OPTION_ALIASES`); a default known
    here is shown as ``[default: X]`` by typer, one resolved later says "Default: X." in its help.

    It edits the typer.Option objects of the commands' signatures before typer builds its click
    commands, so commands defined anywhere in this module get the same treatment."""
    import inspect
    import typing

    from typer.models import ArgumentInfo, DefaultPlaceholder, OptionInfo

    callbacks = [("", application.registered_callback.callback)] if application.registered_callback else []
    for info in application.registered_commands:
        if info.cls is None or info.cls is TyperCommand or isinstance(info.cls, DefaultPlaceholder):
            info.cls = LaptnetCommand
        doc = info.help if isinstance(info.help, str) else inspect.getdoc(info.callback)
        if doc and _shown_whole(doc) != doc:
            info.help = _shown_whole(doc)
        callbacks.append((info.name or info.callback.__name__, info.callback))
    for command, callback in callbacks:
        hints = typing.get_type_hints(callback)
        for name, param in inspect.signature(callback).parameters.items():
            option = param.default
            base, _ = _value_type(hints.get(name))
            if isinstance(option, ArgumentInfo):
                option.metavar = option.metavar or name.upper()
                continue
            if not isinstance(option, OptionInfo):
                continue
            decls = list(option.param_decls or ())
            decls = [OPTION_ALIASES.get(d, d) for d in decls]
            option.param_decls = tuple(decls)
            if command == "train" and option.default is None and "Default" not in (option.help or ""):
                if getattr(TRAIN_DEFAULTS, name, None) is not None:  # resolved from TrainConfig when train runs
                    option.help = (option.help or "").rstrip() + " " + _train_default(name)
            if option.help:  # "Default 4." -> "Default: 4.", the one style
                option.help = _shown_whole(re.sub(r"(^|[.;] )Default (?!:)", r"\1Default: ", option.help))
            if option.metavar is not None:
                continue
            flag = next((d.split("/")[0] for d in decls if d.startswith("--")), None)
            if base is bool:
                option.metavar = ""
            elif flag in OPTION_CHOICES:
                words = "[" + "|".join(OPTION_CHOICES[flag]) + "]"
                # a long list would squeeze the help column: the help sentence lists the words instead
                option.metavar = words if len(words) <= CHOICES_WIDTH else flag.lstrip("-").upper().replace("-", "_")
            elif flag in OPTION_METAVARS:
                option.metavar = OPTION_METAVARS[flag]
            elif typing.get_origin(base) is tuple:
                option.metavar = " ".join(TYPE_METAVARS.get(t, "VALUE") for t in typing.get_args(base))
            else:
                option.metavar = TYPE_METAVARS.get(base, "VALUE")


tidy_options(app)


def _path_options(application: typer.Typer) -> dict:
    """``{command: {parameters whose value is a path}}`` (annotated Path or list[Path]): a --config file's
    relative value of one is relative to the file (experiment.read_experiment)."""
    import typing

    found = {}
    for info in application.registered_commands:
        hints = typing.get_type_hints(info.callback)
        found[info.name or info.callback.__name__] = {name for name, hint in hints.items()
                                                      if _value_type(hint)[0] is Path}
    return found


PATH_OPTIONS = _path_options(app)


def main(argv: list[str] | None = None) -> None:
    """Entry point: run the app, turning LaptnetError into a one-line message and exit status 2."""
    args = list(sys.argv[1:] if argv is None else argv)
    try:
        # Outside standalone mode typer *returns* the exit status of typer.Exit, and Ctrl-C is
        # turned into Exit(130): both must become this process's status.
        status = app(args=args, standalone_mode=False)
        if isinstance(status, int) and status:
            if status == 130:
                typer.echo("interrupted", err=True)
            sys.exit(status)
    except LaptnetError as exc:
        if "--debug" in args:
            raise
        from laptnet_cli.experiment import path_note

        typer.echo(f"error: {exc}{path_note(str(exc))}", err=True)  # a path from a --config file: which one
        sys.exit(2)
    except OSError as exc:  # the system refused a read or write (disk full, read-only, ...) that no check foresaw
        if "--debug" in args:
            raise
        where = f"{exc.filename}: " if exc.filename else ""
        typer.echo(f"error: {where}{exc.strerror or exc}", err=True)
        sys.exit(2)
    except KeyboardInterrupt:
        typer.echo("interrupted", err=True)
        sys.exit(130)
    except typer.Exit as exc:
        sys.exit(exc.exit_code)
    except typer.Abort:
        typer.echo("aborted", err=True)
        sys.exit(1)
    except Exception as exc:  # usage errors (unknown option, missing value, ...) and the like
        usage = _click_exceptions()
        if isinstance(exc, usage.ClickException):
            exc.show()
            sys.exit(exc.exit_code)
        if isinstance(exc, getattr(usage, "Exit", ())):
            sys.exit(exc.exit_code)
        raise


def _click_exceptions():
    """The exception module of the click that typer runs on.

    recent typer vendors click as ``typer._click`` and no longer installs it; older typer
    depends on click itself. Whichever typer is installed raises its own click's exceptions.
    """
    try:
        from typer._click import exceptions
    except ImportError:  # typer with click as a dependency
        from click import exceptions
    return exceptions
