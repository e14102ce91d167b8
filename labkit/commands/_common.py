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


def report_interrupted(kept: dict[str, dict], again: str) -> None:
    """After Ctrl-C in a reconstruction: say on stderr what each touched run holds and how to go
    on (`again`: the command that resumes it); the caller then re-raises (labkit exits 130)."""
    for name, d in kept.items():
        err_console.print(plain(f"interrupted: {name}: {d.get('frames', 0)} frame(s) stored in {d.get('run')}, "
                                f"{d.get('frames_missing', '?')} of {d.get('frames_expected', '?')} requested still "
                                "missing"), highlight=False, soft_wrap=True)
    err_console.print(plain(f"nothing stored is lost; to continue: {again}"), highlight=False, soft_wrap=True)


def fmt(value, spec: str = ".4f", scale: float = 1.0, unit: str = "", missing: str = "n/a") -> str:
    """`value * scale` formatted with `spec` and `unit`, or `missing` when it is None or not finite."""
    import math

    if value is None or not isinstance(value, (int, float)) or not math.isfinite(value):
        return missing
    return f"{value * scale:{spec}}{unit}"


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
