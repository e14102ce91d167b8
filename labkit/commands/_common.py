"""What every command shares: the consoles, the progress bar and JSON printing."""

from __future__ import annotations

import json

import click
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

console = Console()
err_console = Console(stderr=True)


def progress_bar() -> Progress:
    """The progress bar every long command uses (on stderr, so that --json output stays clean)."""
    return Progress(TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
                    TimeRemainingColumn(), console=err_console, transient=False)


def print_json(obj) -> None:
    """Print `obj` as indented JSON on stdout (values JSON does not know as their str())."""
    click.echo(json.dumps(obj, indent=2, default=str))
