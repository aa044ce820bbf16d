"""The ``orchardmap`` command line. One module per command; this root only wires them up.

Command modules import their heavy dependencies inside the command function, so that
``orchardmap --help`` stays fast.
"""

from __future__ import annotations

import importlib
import logging
import sys

import typer

from orchardmap import __version__
from orchardmap.errors import OrchardmapError

app = typer.Typer(
    name="orchardmap",
    help=(
        "Georeferenced 3D voxel canopy prescription maps from a LiDAR + RTK orchard drive.\n\n"
        "Examples:\n\n"
        "  orchardmap demo out/demo\n\n"
        "  orchardmap info drive.pcap\n\n"
        "  orchardmap build drive.pcap -o map.parquet"
    ),
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)

# Each entry: module in orchardmap.cli that defines ``register(app)``.
COMMAND_MODULES: list[str] = [
    "record",
    "replay",
    "info",
    "decode",
    "build",
    "simulate",
    "evaluate",
    "demo",
    "prescribe",
    "trees",
    "guidance",
    "spray",
    "merge",
]


def _version(value: bool) -> None:
    if value:
        typer.echo(f"orchardmap {__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    version: bool = typer.Option(
        False, "--version", callback=_version, is_eager=True, help="Print the version and exit."
    ),
    verbose: bool = typer.Option(False, "--verbose", "-v", help="Log progress details to stderr."),
) -> None:
    logging.basicConfig(
        level=logging.INFO if verbose else logging.WARNING,
        format="%(levelname)s %(name)s: %(message)s",
    )


for _name in COMMAND_MODULES:
    importlib.import_module(f"orchardmap.cli.{_name}").register(app)


def main() -> None:
    """Console entry point: run the app, turning orchardmap errors into a message and exit 1."""
    try:
        app()
    except OrchardmapError as exc:
        typer.secho(f"error: {exc}", fg=typer.colors.RED, err=True)
        sys.exit(1)
    except KeyboardInterrupt:
        typer.secho("interrupted", err=True)
        sys.exit(130)
