"""The ``laptnet`` command line: one thin function per subcommand.

Each function parses and validates its options, then calls a stage module. Stage modules raise
:class:`LaptnetError` for bad input; :func:`main` turns it into a one-line message and exit 2
(a traceback only with ``laptnet --debug ...``).
"""

from __future__ import annotations

import sys
from pathlib import Path

import typer

from laptnet_cli import __version__
from laptnet_cli.errors import LaptnetError
from laptnet_cli.runtime import default_workers

app = typer.Typer(
    name="laptnet",
    help="LiDAR-aided BEV semantic grids (LAPTNet) on nuScenes-format datasets.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)

def _version_callback(value: bool):
    if value:
        typer.echo(f"laptnet {__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    debug: bool = typer.Option(False, "--debug", help="Show full tracebacks instead of one-line errors."),
    version: bool = typer.Option(
        False, "--version", callback=_version_callback, is_eager=True, help="Print the version and exit."
    ),
):
    """LiDAR-aided BEV semantic grids (LAPTNet) on nuScenes-format datasets."""
    # --debug is acted on by main(), which must know it before any command runs.


DATAROOT_OPT = typer.Option(..., "--dataroot", help="Root folder of the nuScenes-format dataset.")
VERSION_OPT = typer.Option(
    "v1.0-trainval", "--version", help="Table folder under DATAROOT (v1.0-mini, v1.0-trainval, or any other name)."
)
# Options every sharded stage (gen-gt, precompute-depth) takes, with one meaning.
SPLIT_OPT = typer.Option(
    None, "--split", help="Only samples of this split (repeatable: train, val, mini_train, ...). Default: all."
)
WORKERS_OPT = typer.Option(None, "--workers", help="Worker processes. Default: the CPU cores available to this "
                                                   "process (its job allocation), at most 8.")
SHARD_INDEX_OPT = typer.Option(0, "--shard-index", help="This job's index in a job array (0-based).")
NUM_SHARDS_OPT = typer.Option(
    1, "--num-shards", help="Jobs in the array; this job does the shards i with i % num_shards == shard_index."
)
OVERWRITE_OPT = typer.Option(
    False, "--overwrite", help="Replace a finished run or one with other settings in --out (default: resume)."
)




# --- info -----------------------------------------------------------------------------------
@app.command()
def info(
    dataroot: Path = DATAROOT_OPT,
    version: str = VERSION_OPT,
    check_files: bool = typer.Option(
        True, "--check-files/--no-check-files", help="Look for missing image and LiDAR files of key frames."
    ),
):
    """Summarise a dataset: scenes, samples, locations, splits, conditions, map layers, missing files."""
    from laptnet_cli.info import print_dataset_info

    print_dataset_info(dataroot, version, check_files=check_files)


# --- gen-gt ---------------------------------------------------------------------------------
@app.command("gen-gt")
def gen_gt(
    dataroot: Path = DATAROOT_OPT,
    version: str = VERSION_OPT,
    out: Path = typer.Option(..., "--out", help="Output folder for manifest.json and the part-* shards (created)."),
    split: list[str] | None = SPLIT_OPT,
    classes: list[str] | None = typer.Option(
        None, "--classes",
        help="Classes, repeatable or comma-separated: vehicle, human, movable_object, or any map polygon layer "
        "(drivable_area, walkway, ped_crossing, carpark_area, ...). Default: vehicle,human,movable_object,"
        "drivable_area,walkway.",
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
        dataroot, version, out, splits=split or None, classes=names, grid=GridConfig(tuple(xbound), tuple(ybound)),
        min_visibility=min_visibility, fmt=fmt, shard_size=shard_size, workers=default_workers(workers),
        shard_index=shard_index,
        num_shards=num_shards, overwrite=overwrite,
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
):
    """Closest-point, min-pooled sparse depth maps per camera for every sample (docs/spec.md section 4)."""
    from laptnet_cli.depth import LidarSettings
    from laptnet_cli.depth.stage import precompute_depth as run

    run(
        dataroot, version, out, splits=split or None, factors=downsample,
        lidar=LidarSettings(nsweeps=nsweeps, min_distance=min_distance), final_dim=final_dim,
        resize=resize, crop=crop, workers=default_workers(workers), shard_size=shard_size, shard_index=shard_index,
        num_shards=num_shards, overwrite=overwrite,
    )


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
        None, "--location", help="Location(s) cycled over the scenes (repeatable; default: all four real names)."
    ),
    condition: list[str] | None = typer.Option(
        None, "--condition",
        help="Conditions cycled over the scenes: day, night, rain, night+rain (repeatable; default: that cycle).",
    ),
    workers: int | None = WORKERS_OPT,
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace the contents of a non-empty --out folder."),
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
    for name, text in enumerate(summary["descriptions"]):
        console.print(f"  scene {name}: {text}")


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
        typer.echo(f"error: {exc}", err=True)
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
        if isinstance(exc, usage.Exit):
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
