"""What every command shares: the consoles, the progress bar and JSON printing."""

from __future__ import annotations

import click
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

from .. import jsonutil

console = Console()
err_console = Console(stderr=True)


def progress_bar() -> Progress:
    """The progress bar every long command uses (on stderr, so that --json output stays clean)."""
    return Progress(TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
                    TimeRemainingColumn(), console=err_console, transient=False)


def print_json(obj) -> None:
    """Print `obj` as indented, strict JSON on stdout (NaN/inf as null, numpy as numbers; see labkit.jsonutil)."""
    click.echo(jsonutil.dumps(obj, indent=2))
