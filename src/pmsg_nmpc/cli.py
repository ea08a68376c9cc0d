"""Command-line interface: ``pmsg-nmpc COMMAND ...``.

Powers on the command line are the positive power delivered to the DC bus, in kW;
speeds are mechanical, in rpm. Bad input ends with one line on stderr and exit status 2.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Annotated, NoReturn

import typer

from pmsg_nmpc.params import MachineParams, ParameterError, bmw_i3, load_machine

app = typer.Typer(
    add_completion=False,
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    help="Control of interior PM synchronous generators feeding a DC microgrid.",
)


def fail(message: str) -> NoReturn:
    """End the command with a one-line error and exit status 2."""
    typer.echo(f"error: {message}", err=True)
    raise typer.Exit(code=2)


def machine_from_option(path: Path | None) -> MachineParams:
    """The machine of ``--machine FILE.toml``, or the BMW i3 of Table I."""
    if path is None:
        return bmw_i3()
    try:
        return load_machine(path)
    except ParameterError as exc:
        fail(str(exc))


MachineOption = Annotated[
    Path | None,
    typer.Option("--machine", help="TOML file with a [machine] table (default: BMW i3, Table I)."),
]
JsonOption = Annotated[bool, typer.Option("--json", help="Print one JSON object instead.")]


def print_json(obj: object) -> None:
    typer.echo(json.dumps(obj, indent=2))


# --- commands of other modules above this line ---


def main() -> None:
    """Console-script entry point."""
    try:
        app()
    except ParameterError as exc:  # bad input found deep inside a command
        typer.echo(f"error: {exc}", err=True)
        sys.exit(2)
