"""`labkit reconstruct`: every frame of a session's recordings in 3D, metrics into the session."""

from __future__ import annotations

from pathlib import Path

import click
from rich.table import Table

from ._common import console, fmt, plain, print_json, progress_bar, report_interrupted
from .params import FRAME_RANGE, RESOLUTION, ModelFamily
from .recon_options import analysis_options, liquid_from


def recon_table(rid: str, d: dict) -> Table:
    """One recording's run summary (labkit.analysis.runs.summarize_run) as a table; unknown
    values (no V_GT, no truth evaluated, no frame reconstructed) read "n/a"."""
    from ..plotting import volume_text

    t = Table(title=plain(f"{rid}: reconstruction ({d['run']})"))
    t.add_column("metric")
    t.add_column("value")
    stored = (f"{d['reconstructed']} of {d['frames']} ({d['flagged']} flagged"
              + (f", {d['suspect']} suspect" if d.get("suspect") else "") + ")")
    if d.get("frames_missing"):
        stored += f"; {d['frames_missing']} of {d['frames_expected']} requested not yet stored"
    rows = [("frames reconstructed", stored), ("V_GT", volume_text(d["V_GT_mm3"]) if d.get("V_GT_mm3") is not None else "n/a"),
            ("bias delta_V", fmt(d.get("delta_V"), ".2f", 100, " %")),
            ("uncertainty sigma_V", fmt(d.get("sigma_V"), ".2f", 100, " %")),
            ("3D-IoU vs ground truth", fmt(d.get("mean_iou"), ".4f", missing="n/a (no truth given)")),
            ("time per frame", fmt(d.get("seconds_per_frame"), ".2f", unit=" s")),
            ("network queries per frame", fmt(d.get("queries_per_frame"), ".0f")),
            ("calibration", f"{fmt(d.get('mm_per_px'), '.5g')} mm/px ({d.get('mm_per_px_source') or '?'}); "
                            f"crosstalk: {d.get('crosstalk_source') or '?'}")]
    setup = d.get("setup") or {}
    if setup.get("view"):
        rows.append(("view", f"{setup['view']['fov_mm']:.3f} mm ({setup.get('view_from', '')})"))
    if setup.get("size_problem"):
        rows.append(("not reconstructed", setup["size_problem"]))
    for k, v in rows:
        t.add_row(k, plain(v))
    return t


@click.command("reconstruct")
@click.argument("target", type=click.Path(exists=True, path_type=Path))
@click.option("--model", "model", help="Model file, or bundled-FAMILY (bundled-C = bundled-glare-points, bundled-E = "
              "bundled-silhouette; default: the bundled model of --variant).")
@click.option("--variant", type=ModelFamily(), default=None,
              help="Model family: C / glare-points (colour exports) or E / silhouette (shadowgraph); default: E on "
              "mono, C on colour exports.")
@click.option("--resolution", type=RESOLUTION, default=128, show_default=True,
              help="Grid resolution: 32 x a power of two (32 ... 1024).")
@click.option("--frames", type=FRAME_RANGE, help="A:B, frames A to B-1 (default: all).")
@click.option("--out", type=click.Path(path_type=Path), help="Folder for the meshes and plots (without it: "
              "metrics into the session only; for a bare export the session goes to labkit_out/ beside it).")
@click.option("--mm-per-px", type=float, help="Pixel scale (default: from the session); stored with the recording.")
@click.option("--recording", "recording", help="Only this recording id of a session.")
@click.option("--truth", type=click.Path(exists=True, dir_okay=False, path_type=Path),
              help="A ground-truth file (format labkit-truth) to evaluate each frame against: true volume and "
              "3D-IoU (one recording only). Nothing is read from beside the export without it.")
@click.option("--format", "mesh_format", type=click.Choice(["ply", "stl", "obj", "glb"]), default="ply",
              show_default=True, help="Mesh file format.")
@click.option("--no-carve", is_flag=True, help="Do not cut the reconstruction to the silhouette's cylinder "
              "(a run of its own).")
@click.option("--fixed-view", is_flag=True, help="Use the model's fixed training view (mm) instead of one scaled to "
              "D0 (a run of its own).")
@click.option("--json", "as_json", is_flag=True)
@analysis_options
def reconstruct_cmd(target, model, variant, resolution, frames, out, mm_per_px, recording, truth, mesh_format,
                    no_carve, fixed_view, as_json, substrate_kind, line_row, liquid_name, rho, sigma, mu, dark, fps):
    """Reconstruct every frame of a SESSION, EXPORT or image FOLDER in 3D; metrics go to the session file.

    A run is named by everything that changes its frames (model, variant, grid, carving, view
    rule, calibration, substrate and liquid settings); running again with the same settings
    resumes it, with other settings it starts a new run beside it. Ctrl-C keeps every frame
    stored so far.
    """
    from ..analysis.reconstruct import RunInterrupted, count_frames, reconstruct
    from ..analysis.session_ops import session_for
    from ..fileutil import check_output_folder
    from ..recon.device import roomy_malloc

    roomy_malloc()  # this process reconstructs: keep freed memory for the next frame

    if out is not None:
        check_output_folder(out, "--out folder")  # before minutes of work, not after
    s, ids = session_for(target, out, fps, mm_per_px)
    if recording:
        ids = [s.recording(recording)["id"]]
    total = count_frames(s, ids, frames)
    try:
        with progress_bar() as bar:
            task = bar.add_task("reconstruct", total=total)
            res = reconstruct(s, ids, model, variant, resolution, frames, out,
                              mm_per_px, truth=truth, on_frame=lambda rid, fr: bar.advance(task),
                              mesh_format=mesh_format, plots=True, substrate_kind=substrate_kind, line_row=line_row,
                              liquid=liquid_from(liquid_name, rho, sigma, mu), dark=dark, carve=not no_carve,
                              scale_free=not fixed_view)
    except RunInterrupted as exc:
        report_interrupted(exc.kept, "run the same labkit reconstruct command again (the frames stored are "
                           "skipped; other settings would start a new run)")
        raise
    if as_json:
        print_json(res)
        return
    for rid, d in res.items():
        console.print(recon_table(rid, d))
        for note in d.get("notes", []):
            console.print(f"note: {plain(note)}", soft_wrap=True)
        for p in d.get("plots", []):
            console.print(f"plot: {plain(p)}", soft_wrap=True)
        console.print(f"metrics: {plain(s.path)} under /{plain(d['where'])}", soft_wrap=True)
        console.print(f"meshes:  {plain(d['meshes'])}" if d["meshes"] else
                      "meshes:  none written (give --out DIR for meshes and plots)", soft_wrap=True)
