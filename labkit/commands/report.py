"""`labkit report`: delta_V, sigma_V and 3D-IoU per substrate and orientation of sessions (CSV, PNG, HTML),
with --table the campaign table of spreading and contact angles (mean +- std over repetitions), and
with --sheets one figure sheet per recording."""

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
@click.option("--table", "table_out", type=click.Path(dir_okay=False, path_type=Path),
              help="Also write the campaign table to this CSV: beta_max, t_max, beta_x/beta_y, advancing and "
                   "receding contact angles, delta_V, sigma_V as mean, std and n per model, substrate and "
                   "orientation; beside it STEM_recordings.csv (one row per recording), STEM.units.csv, and "
                   "Parquet copies where pyarrow is installed.")
@click.option("--sheets", "sheets_out", type=click.Path(file_okay=False, path_type=Path),
              help="Also write one figure sheet (PNG, 11 x 7 in at 200 dpi) per recording and run into this "
                   "folder: volume with the V_GT band, spreading ratios, contact angles, three camera frames "
                   "with the reconstruction's contour.")
def report_cmd(session_paths, out, html_out, run, table_out, sheets_out):
    """Tabulate delta_V, sigma_V and 3D-IoU per substrate and orientation of SESSION... (campaign report)."""
    from ..campaign.report import write_report
    from ..fileutil import check_output_folder, check_output_path
    from ..io.session import Session

    # every output checked before any session is read or any figure drawn
    check_output_folder(out or session_paths[0].parent / "report", "report folder")
    if html_out:
        check_output_path(html_out, "HTML page")
    if table_out:
        check_output_path(table_out, "campaign table")
    if sheets_out:
        check_output_folder(sheets_out, "figure sheet folder")
    sessions = [Session(p) for p in session_paths]
    if table_out:  # refused before anything is written when no run holds what it tabulates
        from ..campaign.tables import recording_rows

        table_rows = recording_rows(sessions, run)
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
    if table_out:
        _print_campaign_table(table_rows, table_out)
    if html_out:
        from ..campaign.html import write_html

        console.print(str(write_html(sessions, html_out, run)), markup=False)
    if sheets_out:
        from ..campaign.sheets import write_sheets

        sheets = write_sheets(sessions, sheets_out, run)
        console.print(f"{len(sheets)} figure sheets in {sheets_out}", markup=False)


def _pm(g: dict, q: str, spec: str, scale: float = 1.0) -> str:
    """A group's quantity `q` as "mean±std (n)" ("n/a" where no recording knows it); mean±std is one
    word, so a narrow console puts (n) on the next line and never splits the numbers."""
    if not g[f"{q}_n"]:
        return "n/a"
    return f"{fmt(g[f'{q}_mean'], spec, scale)}±{fmt(g[f'{q}_std'], spec, scale)} ({g[f'{q}_n']})"


def _print_campaign_table(rows: list[dict], path: Path) -> None:
    """Write the campaign table (labkit.campaign.tables) to `path` and print it, then the files."""
    from ..campaign.tables import table, write_table

    groups = table(rows)
    paths, note = write_table(groups, rows, path)
    t = new_table("spreading and contact angles per substrate and orientation: mean±std (n)",
                  ("model", "substrate", "alpha", "recordings", "beta_max", "t_max ms", "beta_x/beta_y",
                   "theta_adv deg", "theta_rec deg", "delta_V %", "sigma_V %", "outcomes"),
                  words=("beta_max", "t_max ms", "beta_x/beta_y", "theta_adv deg", "theta_rec deg", "delta_V %",
                         "sigma_V %", "outcomes"))
    for g in groups:
        t.add_row(plain(g["variant"]), plain(g["substrate"]), fmt(g["alpha_deg"], "g"), str(g["recordings"]),
                  _pm(g, "beta_max", ".3f"), _pm(g, "t_max_ms", ".3f"), _pm(g, "anisotropy", ".3f"),
                  _pm(g, "theta_adv_deg", ".1f"), _pm(g, "theta_rec_deg", ".1f"), _pm(g, "delta_V", ".2f", 100),
                  _pm(g, "sigma_V", ".2f", 100), plain(g["outcomes"]))
    print_table(t)
    if note:
        console.print(f"[yellow]{plain(note)}[/]")
    console.print("\n".join(str(p) for p in paths), markup=False)
