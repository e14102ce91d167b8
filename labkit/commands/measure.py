"""`labkit measure`: V_GT, D0, U0, contact, We/Re/Oh/Bo and the substrate line of each recording."""

from __future__ import annotations

from pathlib import Path

import click
from rich.table import Table

from ._common import console, print_json


def measure_table(rid: str, d: dict) -> Table:
    """One recording's measurement (as `labkit.analysis.measure` returns it) as a table."""
    t = Table(title=f"{rid}")
    t.add_column("quantity")
    t.add_column("value")
    line = d["substrate_line"]
    rows = [("V_GT", f"{d['V_GT_mm3']:.4f} uL (std {d['V_GT_std_mm3']:.4f})"), ("D0", f"{d['D0_mm']:.4f} mm"),
            ("U0", f"{d['U0_m_s']:.4f} m/s"), ("contact frame", str(d["contact_frame"])),
            ("contact time", f"{d['contact_time_s'] * 1e3:.3f} ms (lift-off at frame {d['liftoff_frame']})"
             if d.get("liftoff_frame", -1) >= 0 else "no lift-off in the clip"),
            ("We / Re / Oh / Bo", f"{d['We']:.2f} / {d['Re']:.0f} / {d['Oh']:.5f} / {d['Bo']:.3f}"),
            ("substrate line", f"row {line['intercept']:.2f} + {line['slope']:.5f} col, residual "
                               f"{line['residual_px']:.3f} px, confidence {line['confidence']:.2f}")]
    for k, v in rows:
        t.add_row(k, v)
    return t


@click.command("measure")
@click.argument("target", type=click.Path(exists=True, path_type=Path))
@click.option("--mm-per-px", type=float, help="Pixel scale (default: from the session).")
@click.option("--out", type=click.Path(path_type=Path), help="For a bare export: folder of its session.")
@click.option("--json", "as_json", is_flag=True)
def measure_cmd(target, mm_per_px, out, as_json):
    """Measure drops (V_GT, D0, U0, contact, We/Re/Oh, substrate line) of a SESSION or EXPORT."""
    from ..analysis.measure import measure
    from ..analysis.session_ops import session_for

    s, ids = session_for(target, out)
    res = measure(s, ids, mm_per_px)
    if as_json:
        print_json(res)
        return
    for rid, d in res.items():
        console.print(measure_table(rid, d))
