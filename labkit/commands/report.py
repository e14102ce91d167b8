"""`labkit report`: delta_V, sigma_V and 3D-IoU per substrate and orientation of a session."""

from __future__ import annotations

from pathlib import Path

import click
from rich.table import Table

from ._common import console, plain


@click.command("report")
@click.argument("session_path", type=click.Path(exists=True, path_type=Path))
@click.option("--out", type=click.Path(path_type=Path), help="Folder for report.csv and report.png "
              "(default: beside the session).")
@click.option("--run", help="Only this reconstruction run (default: all).")
def report_cmd(session_path, out, run):
    """Tabulate delta_V, sigma_V and 3D-IoU per substrate and orientation (campaign report)."""
    from ..io.session import Session
    from ..report import write_report

    groups, csv_path, png = write_report(Session(session_path), out or session_path.parent / "report", run)
    t = Table(title=f"reconstruction per substrate and orientation ({plain(session_path.name)})")
    for col in ("model", "substrate", "alpha", "recordings", "delta_V %", "sigma_V %", "3D-IoU"):
        t.add_column(col)
    for g in groups:
        t.add_row(plain(g["variant"]), plain(g["substrate"]), f"{g['alpha_deg']:g}", str(g["recordings"]),
                  f"{100 * g['delta_V']:.2f}", f"{100 * g['sigma_V']:.2f}",
                  f"{g['mean_iou']:.4f}" if g["mean_iou"] == g["mean_iou"] else "n/a")
    console.print(t)
    console.print(f"{csv_path}\n{png}", markup=False)
