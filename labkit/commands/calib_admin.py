"""`labkit calibrations list|remove`: see and remove the calibrations stored in a session."""

from __future__ import annotations

from pathlib import Path

import click
from rich.table import Table

from ._common import console, plain, print_json


@click.group()
def calibrations():
    """List or remove a session's stored calibrations (scale, crosstalk, ...)."""


@calibrations.command("list")
@click.argument("session_path", type=click.Path(exists=True, path_type=Path))
@click.option("--json", "as_json", is_flag=True, help="Print JSON.")
def calibrations_list(session_path, as_json):
    """Every calibration stored in SESSION_PATH, with when it was written."""
    from ..calib.admin import list_calibrations
    from ..io.session import Session

    items = list_calibrations(Session(session_path))
    if as_json:
        return print_json(items)
    if not items:
        console.print(f"{plain(session_path)}: no calibrations stored")
        return
    t = Table(title=f"calibrations in {plain(session_path)}")
    for col in ("name", "written at", "datasets", "details"):
        t.add_column(col)
    for c in items:
        details = {k: v for k, v in c.items() if k not in ("name", "written_at", "datasets", "labkit_version")}
        t.add_row(plain(c["name"]), plain(str(c.get("written_at", ""))),
                  plain(", ".join(f"{k} {tuple(v)}" for k, v in c["datasets"].items())), plain(str(details)[:80]))
    console.print(t)


@calibrations.command("remove")
@click.argument("session_path", type=click.Path(exists=True, path_type=Path))
@click.argument("name")
def calibrations_remove(session_path, name):
    """Remove calibration NAME (e.g. a bad crosstalk matrix) from SESSION_PATH; the journal keeps a note."""
    from ..calib.admin import remove_calibration
    from ..io.session import Session

    remove_calibration(Session(session_path), name)
    console.print(f"removed calibration {plain(name)} from {plain(session_path)}")
