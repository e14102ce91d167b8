"""`labkit inspect`: print the header of a recording (any format labkit reads)."""

from __future__ import annotations

from pathlib import Path

import click
from rich.table import Table

from ._common import console, plain, print_json


@click.command()
@click.argument("path", type=click.Path(path_type=Path))
@click.option("--json", "as_json", is_flag=True, help="Print the header as JSON.")
def inspect(path: Path, as_json: bool):
    """Print the header of a recording: a Photron export (.cih, .cihx or .mraw), an image folder
    (numbered frames with their labkit_images.json) or a multi-page TIFF stack."""
    from ..io import recording

    rec = recording.open(path)
    info = {**rec.header.summary(), "format": rec.format, "mm_per_px": rec.mm_per_px}
    if as_json:
        print_json(info)
        return
    t = Table(title=plain(rec.header_path.name), show_header=False)
    units = {"fps": "frames/s", "shutter_s": "s"}
    for k, v in info.items():
        t.add_row(plain(k), plain(f"{v} {units.get(k, '')}".strip()))
    t.add_row("duration", f"{len(rec) / info['fps']:.6g} s" if info["fps"] else "?")
    console.print(t)
