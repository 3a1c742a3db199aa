"""Command-line interface: thin click commands over the library."""

from __future__ import annotations

import sys
import warnings
from pathlib import Path
from typing import TYPE_CHECKING, TextIO

import click

from dustdata import __version__
from dustdata.errors import DustdataError

if TYPE_CHECKING:
    from collections.abc import Sequence

EXIT_BAD_INPUT = 2


@click.group()
@click.version_option(__version__, prog_name="dustdata")
def cli() -> None:
    """Turn dusty LiDAR recordings into labeled, versioned datasets."""


@cli.command()
@click.argument("path", type=click.Path(path_type=Path))
@click.option("--meta", type=click.Path(path_type=Path), help="Ouster metadata JSON (default: PATH with .json)")
def info(path: Path, meta: Path | None) -> None:
    """Print what a recording holds: sensor, profile, sweeps, duration, packets."""
    from dustdata.sources import open_source  # noqa: PLC0415 - keep start-up fast

    click.echo(open_source(path, meta=meta).describe())


@cli.command()
@click.argument("path", type=click.Path(path_type=Path))
@click.option("--meta", type=click.Path(path_type=Path), help="Ouster metadata JSON (default: PATH with .json)")
@click.option("--out", required=True, type=click.Path(path_type=Path), help="store directory to create")
@click.option("--name", help="recording name (default: file stem)")
@click.option("--partial", is_flag=True, help="keep partial first/last sweeps")
def ingest(path: Path, meta: Path | None, out: Path, name: str | None, partial: bool) -> None:
    """Write a one-recording store: every return with range > 0, both echoes."""
    from dustdata.ingest import ingest_recording  # noqa: PLC0415

    summary = ingest_recording(path, out, meta=meta, name=name, keep_partial=partial)
    click.echo(summary.describe())


def _one_line_warning(
    message: Warning | str,
    category: type[Warning],
    filename: str,
    lineno: int,
    file: TextIO | None = None,
    line: str | None = None,
) -> None:
    del category, filename, lineno, file, line
    click.echo(f"dustdata: warning: {message}", err=True)


def main(argv: Sequence[str] | None = None) -> None:
    """Entry point: bad input becomes one line on stderr and exit code 2."""
    warnings.showwarning = _one_line_warning
    try:
        status = cli.main(args=argv, standalone_mode=False, prog_name="dustdata")
    except DustdataError as error:
        click.echo(f"dustdata: error: {error}", err=True)
        sys.exit(EXIT_BAD_INPUT)
    except click.exceptions.Abort:
        click.echo("dustdata: aborted", err=True)
        sys.exit(130)
    except click.ClickException as error:
        error.show()
        sys.exit(error.exit_code)
    # Commands signal failure by raising click.exceptions.Exit(code), returned here.
    sys.exit(status if isinstance(status, int) else 0)


if __name__ == "__main__":
    main()
