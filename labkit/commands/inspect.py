"""`labkit inspect`: print the header of a Photron export."""

from __future__ import annotations

from pathlib import Path

import click
from rich.table import Table

from ._common import console, plain, print_json


@click.command()
@click.argument("path", type=click.Path(path_type=Path))
@click.option("--json", "as_json", is_flag=True, help="Print the header as JSON.")
def inspect(path: Path, as_json: bool):
    """Print the header of a Photron export (.cih, .cihx or .mraw)."""
    from ..io import photron

    rec = photron.open(path)
    info = rec.header.summary()
    if as_json:
        print_json(info)
        return
    t = Table(title=plain(rec.header_path.name), show_header=False)
    units = {"fps": "frames/s", "shutter_s": "s"}
    for k, v in info.items():
        t.add_row(plain(k), plain(f"{v} {units.get(k, '')}".strip()))
    t.add_row("duration", f"{len(rec) / info['fps']:.6g} s" if info["fps"] else "?")
    console.print(t)
