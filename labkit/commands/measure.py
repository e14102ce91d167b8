"""`labkit measure`: V_GT, D0, U0, contact, We/Re/Oh/Bo and the substrate line of each recording."""

from __future__ import annotations

from pathlib import Path

import click
from rich.table import Table

from ._common import console, err_console, plain, print_json
from .recon_options import analysis_options, liquid_from


def measure_table(rid: str, d: dict) -> Table:
    """One recording's measurement (as `labkit.analysis.measure` returns it) as a table."""
    t = Table(title=plain(rid))
    t.add_column("quantity")
    t.add_column("value")
    line = d["substrate_line"]
    from ..plotting import volume_text

    rows = [("V_GT", volume_text(d["V_GT_mm3"], d.get("V_GT_std_mm3"))), ("D0", f"{d['D0_mm']:.4f} mm"),
            ("U0", f"{d['U0_m_s']:.4f} m/s"), ("contact frame", str(d["contact_frame"])),
            ("contact time", f"{d['contact_time_s'] * 1e3:.3f} ms (lift-off at frame {d['liftoff_frame']})"
             if d.get("liftoff_frame", -1) >= 0 else "no lift-off in the clip"),
            ("We / Re / Oh / Bo", f"{d['We']:.2f} / {d['Re']:.0f} / {d['Oh']:.5f} / {d['Bo']:.3f}"),
            ("calibration", f"{d['mm_per_px']:.5g} mm/px ({d.get('mm_per_px_source', '?')}); crosstalk: "
                            f"{d.get('crosstalk_source', '?')}"),
            ("substrate line", f"{line.get('kind', 'dark')}: row {line['intercept']:.2f} + {line['slope']:.5f} col, "
                               f"residual {line['residual_px']:.3f} px, confidence {line['confidence']:.2f}")]
    if d.get("liquid"):
        rows.insert(5, ("liquid", d["liquid"].get("name", "")))
    for k, v in rows:
        t.add_row(k, plain(v))
    return t


@click.command("measure")
@click.argument("target", type=click.Path(exists=True, path_type=Path))
@click.option("--mm-per-px", type=float, help="Pixel scale (default: from the session).")
@click.option("--out", type=click.Path(path_type=Path), help="For a bare export: folder of its session "
              "(default: labkit_out/ beside the export).")
@click.option("--recording", "recordings", multiple=True, help="Only this recording id of a session (repeatable).")
@click.option("--json", "as_json", is_flag=True)
@analysis_options
def measure_cmd(target, mm_per_px, out, recordings, as_json, substrate_kind, line_row, liquid_name, rho, sigma, mu,
                dark, fps):
    """Measure drops (V_GT, D0, U0, contact, We/Re/Oh, substrate line) of a SESSION, EXPORT or image FOLDER.

    A recording that cannot be measured is named with the reason; the others are still measured
    and stored, and the command then exits with status 1."""
    from ..analysis.measure import measure_each
    from ..analysis.session_ops import session_for
    from ..errors import LabkitError

    s, ids = session_for(target, out, fps, mm_per_px)
    if recordings:
        ids = [s.recording(r)["id"] for r in recordings]
    res, failed = measure_each(s, ids, mm_per_px, substrate_kind=substrate_kind, line_row=line_row,
                               liquid=liquid_from(liquid_name, rho, sigma, mu), dark=dark)
    if as_json:
        print_json(res)
    else:
        for rid, d in res.items():
            console.print(measure_table(rid, d))
        console.print(f"stored in {plain(s.path)} under /measurements/", soft_wrap=True)
    if failed:
        for rid, why in failed.items():
            err_console.print(f"[red]not measured:[/] {plain(rid)}: {plain(why)}", highlight=False, soft_wrap=True)
        raise LabkitError(f"{len(failed)} of {len(ids)} recording(s) not measured: {', '.join(failed)}")
