"""Terminal tables keep ids and names whole: piped output (80 columns unless COLUMNS says
otherwise) folds file names and free text instead, and never cuts a recording id, a substrate
name, a run name or a status."""

import io
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from rich.console import Console

from labkit.commands._common import layout_table, new_table, print_table
from labkit.io import photron
from labkit.io.session import Session

SUBSTRATE = "SiOx_dipcoated"
LONG_SUBSTRATE = "SiOx_dip_coated_hydrophobic_batch7"


def _labkit(*args, columns=80):
    """Run the labkit CLI in a subprocess with its stdout piped (not a terminal)."""
    env = {**os.environ, "COLUMNS": str(columns)}
    env.pop("FORCE_COLOR", None)
    r = subprocess.run([sys.executable, "-c", "from labkit.cli import main; main()", *map(str, args)],
                       capture_output=True, text=True, env=env, timeout=120)
    assert r.returncode == 0, r.stderr
    return r.stdout


def _session(tmp_path, substrate=SUBSTRATE, count=3):
    s = Session.create(tmp_path / "campaign.h5")
    for k in range(count):
        hp = photron.write(tmp_path / f"drop_export_{k:03d}_{substrate}_left_camera", np.full((2, 32, 48), 3000,
                                                                                             np.uint16),
                           fps=20538, bit_depth=12)
        s.add_recording(hp, {"substrate": substrate, "alpha_deg": 45.0})
    return s


def _cells(out):
    """Every whitespace- or border-separated token of the output."""
    return set(out.replace("│", " ").replace("┃", " ").split())


def test_session_list_piped_at_80_columns_keeps_ids_whole(tmp_path):
    s = _session(tmp_path)
    out = _labkit("session", "list", s.path)
    tokens = _cells(out)
    assert {"rec_00001", "rec_00002", "rec_00003", SUBSTRATE} <= tokens, out
    assert max(map(len, out.splitlines())) <= 80, out  # it fits: the export's file name folds instead
    assert "drop_export_000_" not in tokens  # (folded, so it is the long column that gave way)


def test_session_list_with_a_longer_name_than_fits(tmp_path):
    """Whole columns wider than 80 together: printed wider than the console, never cut."""
    s = _session(tmp_path, LONG_SUBSTRATE, count=2)
    out = _labkit("session", "list", s.path)
    assert {"rec_00001", "rec_00002", LONG_SUBSTRATE} <= _cells(out), out
    assert "…" not in out


def test_report_piped_at_80_columns_keeps_names_and_status_whole(tmp_path):
    pytest.importorskip("trimesh")
    sys.path.insert(0, str(Path(__file__).parent))
    from test_report_html import _session as run_session

    s = run_session(tmp_path, substrate=SUBSTRATE, drop_contours_of=3, run="C_r64_3f9a2c1d")
    out = _labkit("report", s.path, "--out", tmp_path / "rep")
    lines = out.splitlines()
    row = next(line for line in lines if SUBSTRATE in line)
    assert "1 incomplete" in row and "45" in row.split() and "…" not in out, out
    out = _labkit("session", "list", s.path)
    assert {"rec_00001", "C_r64_3f9a2c1d:", "(incomplete)"} <= _cells(out), out  # the run name is not split


def _render(t, width):
    buf = io.StringIO()
    print_table(t, Console(file=buf, width=width, color_system=None))
    return buf.getvalue()


def test_layout_folds_free_text_and_keeps_whole_columns():
    t = new_table("t", ("id", "notes", "status"), fold=("notes",))
    t.add_row("rec_00042", "x" * 100, "[red]3 incomplete[/]")
    out = _render(t, 40)
    assert max(map(len, out.splitlines())) <= 40
    assert "rec_00042" in out and "3 incomplete" in out and "x" * 8 in out and "x" * 30 not in out
    t = new_table("t", ("id", "runs"), words=("runs",))
    t.add_row("rec_00001", "C_r64_3f9a2c1d: 6/10 (incomplete)\nD_r32_aa: complete")
    out = _render(t, 30)
    assert {"C_r64_3f9a2c1d:", "D_r32_aa:", "(incomplete)"} <= _cells(out)
    t = new_table("t", ("id", "substrate"))
    t.add_row("rec_00001", LONG_SUBSTRATE)
    assert layout_table(t, 30) > 30  # the whole columns alone are wider: the table is not squeezed
    out = _render(t, 30)
    assert {"rec_00001", LONG_SUBSTRATE} <= _cells(out)
