"""The ``laptnet`` command line: one thin function per subcommand.

Each function parses and validates its options, then calls a stage module. Stage modules raise
:class:`LaptnetError` for bad input; :func:`main` turns it into a one-line message and exit 2
(a traceback only with ``laptnet --debug ...``).
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import List, Optional

import typer

from laptnet_cli import __version__
from laptnet_cli.errors import LaptnetError

app = typer.Typer(
    name="laptnet",
    help="LiDAR-aided BEV semantic grids (LAPTNet) on nuScenes-format datasets.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)

_state = {"debug": False}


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
    _state["debug"] = debug


DATAROOT_OPT = typer.Option(..., "--dataroot", help="Root folder of the nuScenes-format dataset.")
VERSION_OPT = typer.Option(
    "v1.0-trainval", "--version", help="Table folder under DATAROOT (v1.0-mini, v1.0-trainval, or any other name)."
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


def main(argv: Optional[List[str]] = None) -> None:
    """Entry point: run the app, turning LaptnetError into a one-line message and exit status 2."""
    args = list(sys.argv[1:] if argv is None else argv)
    try:
        app(args=args, standalone_mode=False)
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
    except Exception as exc:  # click usage errors and the like
        import click

        if isinstance(exc, click.exceptions.ClickException):
            exc.show()
            sys.exit(exc.exit_code)
        if isinstance(exc, click.exceptions.Exit):
            sys.exit(exc.exit_code)
        raise
