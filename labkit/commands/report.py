"""`labkit report`: delta_V, sigma_V and 3D-IoU per substrate and orientation of sessions (CSV, PNG, HTML)."""

from __future__ import annotations

from pathlib import Path

import click
from ._common import console, fmt, new_table, plain, print_table


@click.command("report")
@click.argument("session_paths", nargs=-1, required=True, type=click.Path(exists=True, path_type=Path))
@click.option("--out", type=click.Path(path_type=Path), help="Folder for report.csv and report.png "
              "(default: beside the first session).")
@click.option("--html", "html_out", type=click.Path(dir_okay=False, path_type=Path),
              help="Also write the interactive campaign page (one self-contained, offline HTML file).")
@click.option("--run", help="Only this reconstruction run (default: all).")
def report_cmd(session_paths, out, html_out, run):
    """Tabulate delta_V, sigma_V and 3D-IoU per substrate and orientation of SESSION... (campaign report)."""
    from ..campaign.report import write_report
    from ..fileutil import check_output_folder, check_output_path
    from ..io.session import Session

    # both outputs checked before any session is read or any figure drawn
    check_output_folder(out or session_paths[0].parent / "report", "report folder")
    if html_out:
        check_output_path(html_out, "HTML page")
    sessions = [Session(p) for p in session_paths]
    first = session_paths[0]
    groups, csv_path, png = write_report(sessions, out or first.parent / "report", run)
    names = ", ".join(plain(p.name) for p in session_paths)
    t = new_table(f"reconstruction per substrate and orientation ({names})",
                  ("model", "substrate", "alpha", "recordings", "delta_V %", "sigma_V %", "3D-IoU", "status"))
    for g in groups:
        t.add_row(plain(g["variant"]), plain(g["substrate"]), fmt(g["alpha_deg"], "g"), str(g["recordings"]),
                  fmt(g["delta_V"], ".2f", 100), fmt(g["sigma_V"], ".2f", 100), fmt(g["mean_iou"]),
                  "complete" if g["complete"] else f"[red]{g['incomplete_recordings']} incomplete[/]")
    print_table(t)
    if not all(g["complete"] for g in groups):
        console.print("[yellow]some runs are incomplete (frames missing or partial): 'labkit reprocess' finishes them[/]")
    console.print(f"{csv_path}\n{png}", markup=False)
    if html_out:
        from ..campaign.html import write_html

        console.print(str(write_html(sessions, html_out, run)), markup=False)
