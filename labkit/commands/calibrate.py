"""`labkit calibrate scale|crosstalk`: store a session's calibrations."""

from __future__ import annotations

from pathlib import Path

import click
from rich.table import Table

from ._common import console, plain
from .params import FRAME_RANGE


@click.group()
def calibrate():
    """Store calibrations (pixel scale, crosstalk) in a session file."""


@calibrate.command("scale")
@click.argument("session_path", type=click.Path(exists=True, path_type=Path))
@click.option("--mm-per-px", type=float, help="Object-side pixel size in mm (e.g. from a calibration target).")
@click.option("--cannula-od-mm", type=float, help="Measure the scale from the cannula of this outer diameter.")
@click.option("--recording", help="Recording whose frame shows the cannula (with --cannula-od-mm).")
@click.option("--frame", default=0, show_default=True, help="Frame index to measure the cannula in.")
@click.option("--rows", type=FRAME_RANGE, default="0:20", show_default=True, help="Image rows A:B crossing the cannula.")
@click.option("--source", default="user", show_default=True, help="Where a given --mm-per-px comes from.")
def calibrate_scale(session_path, mm_per_px, cannula_od_mm, recording, frame, rows, source):
    """Store the pixel scale (mm per pixel) of a session: given, or measured from the cannula."""
    from ..analysis.calibrate import calibrate_scale as store_scale
    from ..io.session import Session

    attrs = store_scale(Session(session_path), mm_per_px, cannula_od_mm, recording, frame, rows, source)
    console.print(f"scale {attrs['mm_per_px']:.6g} mm/px ({plain(attrs['source'])}) stored in {plain(session_path)}")


@calibrate.command("crosstalk")
@click.argument("session_path", type=click.Path(exists=True, path_type=Path))
@click.option("--red", "red", help="Recording id with the red LED alone.")
@click.option("--green", "green", help="Recording id with the green LED alone.")
@click.option("--blue", "blue", help="Recording id with the blue backlight alone.")
@click.option("--dark", help="Recording id of a dark frame (default: 0 counts).")
@click.option("--synthetic", is_flag=True, help="Instead: store the synthetic sensor's matrix and dark level, "
              "on purpose (recorded as assumed, not measured).")
def calibrate_crosstalk(session_path, red, green, blue, dark, synthetic):
    """Estimate the 3x3 crosstalk matrix from single-light recordings of a session.

    Colour recordings of a real camera are not measured or reconstructed without it (labkit's
    simulated camera uses the synthetic sensor's, which rendered them)."""
    from ..analysis.calibrate import calibrate_crosstalk as store_crosstalk
    from ..analysis.calibrate import store_synthetic_crosstalk
    from ..errors import LabkitError
    from ..io.session import Session

    lights = {"--red": red, "--green": green, "--blue": blue}
    if synthetic:
        if any(lights.values()) or dark:
            raise LabkitError("--synthetic takes no recordings (--red/--green/--blue/--dark)")
        ct = store_synthetic_crosstalk(Session(session_path))
    else:
        missing = [k for k, v in lights.items() if not v]
        if missing:
            raise LabkitError(f"missing {', '.join(missing)}: give the recording id of each light alone "
                              "(or --synthetic)")
        ct = store_crosstalk(Session(session_path), red, green, blue, dark)
    t = Table(title="crosstalk T (column = light, row = camera channel)")
    t.add_column("")
    for name in ("red LED", "green LED", "blue backlight"):
        t.add_column(name)
    for i, ch in enumerate("RGB"):
        t.add_row(ch, *[f"{v:.4f}" for v in ct.matrix[i]])
    console.print(t)
    console.print(f"condition number {ct.condition:.3f}")
