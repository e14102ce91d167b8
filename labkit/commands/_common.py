"""What every command shares: the consoles, the progress bar and JSON printing."""

from __future__ import annotations

import click
from rich.console import Console
from rich.markup import escape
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



# C0 controls except tab and newline, DEL and C1 controls: shown as \xNN, never sent to the terminal
_CONTROL = {c: f"\\x{c:02x}" for c in [*range(0x00, 0x09), *range(0x0b, 0x20), *range(0x7f, 0xa0)]}


def plain(value) -> str:
    """`value` as text that is safe to print through rich: control characters (ESC, ...) shown as
    \\xNN and square brackets escaped, so that user-supplied text (file names, header fields,
    substrate names, protocol prompts, error messages) is printed as it is and never read as markup."""
    return escape(str(value).translate(_CONTROL))
