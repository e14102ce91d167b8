"""Campaign tables (labkit.campaign.tables): recordings grouped by model, substrate and orientation,
mean, sample std and n of each surface quantity, NaN left out, files read back with the csv module,
and `labkit report --table` on the command line. The sessions are built here through the run
writer from per-frame surface rows whose per-recording answers are known in closed form."""

import csv
import math

import numpy as np
import pytest

from labkit.analysis.runs import RunSpec, RunWriter
from labkit.analysis.surface import FrameSurface, empty_row
from labkit.campaign.tables import QUANTITIES, mean_std_n, recording_rows, table, table_columns, write_table
from labkit.errors import SessionError
from labkit.io import photron
from labkit.io.session import Session
from labkit.recon.pipeline import FrameResult

FPS = 10000.0
CONTACT = 1          # export index of the contact frame
PEAK = 4             # export index of the widest footprint
D0 = 2.0             # mm
PROFILE = np.array([0.25, 0.5, 0.75, 1.0, 0.75, 0.5, 0.25])  # r / r_max of frames 1 ... 7
T_MAX_MS = (PEAK - CONTACT) / FPS * 1e3


def _spec(variant="C", resolution=128):
    return RunSpec(variant, "0" * 64, {"fov_mm": 2.56, "z_bottom_mm": -0.2, "size_px": 128},
                   {"resolution": resolution}, 0.01, None, 4)


#: the crop geometry of the camera runs: world (x, z) mm -> frame (col, row) px
GEOM = {"axis_col": 64.0, "row0": 80.0, "slope": 0.0, "mm_per_px": 0.04}


def _camera_frames(radii_mm):
    """Camera frames drawn with numpy: a dark half disk of each radius (mm) on the substrate row
    GEOM["row0"] at the axis column, a dark substrate below; frame 0 without a drop."""
    rows, cols = np.mgrid[0:96, 0:128]
    out = np.full((1 + len(radii_mm), 96, 128), 3000, np.uint16)
    for k, r in enumerate(radii_mm, start=1):
        rp = r / GEOM["mm_per_px"]
        out[k][(rows - GEOM["row0"]) ** 2 + (cols - GEOM["axis_col"]) ** 2 < rp ** 2] = 300
    out[:, int(GEOM["row0"]):] = 200
    return out


def _arc(r_mm, n=24):
    """In-plane contour of a half circle of radius r (mm) on z = 0: (2n, 2) (x, z) mm segment ends."""
    phi = np.linspace(0.0, np.pi, n + 1)
    p = np.stack([r_mm * np.cos(phi), r_mm * np.sin(phi)], 1)
    return np.stack([p[:-1], p[1:]], 1).reshape(-1, 2)


def add_recording(s, tmp_path, substrate, alpha, beta, aniso=1.0, theta_adv=110.0, theta_rec=60.0,
                  volumes=(4.0, 4.0), V_GT=4.0, recede=True, variant="C", resolution=128, rec_id=None,
                  camera=False, geometry=True):
    """Register a tiny export and store one run whose frames spread to beta_A = `beta` at frame PEAK
    (beta_x / beta_y = `aniso` throughout), with theta_adv while the footprint grows and theta_rec
    while it shrinks (`recede` False: it stops growing and never recedes); frame 0 is flagged.
    `camera`: the export holds the drop's frames and the run its in-plane contours (half circles of
    the footprint radius) and, with `geometry`, its crop geometry. Returns the recording id."""
    profile = PROFILE if recede else np.maximum.accumulate(PROFILE)  # grows, then stays
    radii = beta * D0 / 2 * profile
    if rec_id is None:
        k = len(list(tmp_path.glob("export_*")))
        pixels = _camera_frames(radii) if camera else np.full((2, 16, 24), 3000, np.uint16)
        hp = photron.write(tmp_path / f"export_{k:03d}", pixels, fps=FPS, bit_depth=12)
        rec_id, _ = s.add_recording(hp, {"substrate": substrate, "alpha_deg": alpha})
        s.write_group(f"measurements/{rec_id}", {}, {"V_GT_mm3": V_GT, "contact_frame": CONTACT})
    w = RunWriter(s, rec_id, _spec(variant, resolution), (0, 1 + len(PROFILE)))
    w.begin()
    w.describe({"setup": {"D0_view_mm": D0}, "measurement": {"V_GT_mm3": V_GT},
                **({"geometry": GEOM} if camera and geometry else {})})
    frames, surfaces = [FrameResult(0, 0.0, False, "no drop in the view")], [None]
    vols = np.resize(np.asarray(volumes, float), len(profile))
    for i, p in enumerate(profile, start=1):
        r = beta * D0 / 2 * p
        b = 2 * r / D0
        grow = i <= PEAK
        v = {**empty_row(), "footprint_area_mm2": math.pi * r * r, "footprint_radius_mm": r, "beta_A": b,
             "beta_x": b * math.sqrt(aniso), "beta_y": b / math.sqrt(aniso), "theta_mean_deg":
             theta_adv if grow else theta_rec, "detached": False, "components": 1, "airborne": 0}
        v.update(theta_min_deg=v["theta_mean_deg"] - 5.0, theta_max_deg=v["theta_mean_deg"] + 5.0)
        frames.append(FrameResult(i, i / FPS, True, "", volume_mm3=float(vols[i - 1]),
                                  contours={"in_plane_xz": _arc(r)} if camera else {}))
        surfaces.append(FrameSurface(v))
    w.store(frames, surfaces)
    w.finish()
    return rec_id


@pytest.fixture(scope="module")
def campaign(tmp_path_factory):
    """PLA at 0 deg (three drops), PLA at 90 deg (two), PDMS of unknown orientation (one); built once
    (the tests only read it)."""
    tmp_path = tmp_path_factory.mktemp("campaign")
    s = Session.create(tmp_path / "campaign.h5")
    for beta, a in ((1.5, 1.2), (1.6, 1.3), (1.7, 1.4)):
        add_recording(s, tmp_path, "PLA", 0.0, beta, aniso=a, theta_adv=100.0 + 10 * (beta - 1.5) / 0.1)
    add_recording(s, tmp_path, "PLA", 90.0, 2.0, aniso=0.8, volumes=(3.0, 5.0))
    add_recording(s, tmp_path, "PLA", 90.0, 2.2, aniso=0.9, recede=False)
    add_recording(s, tmp_path, "PDMS", None, 1.9)
    return s


def test_mean_std_n_leaves_out_nan_and_none():
    assert mean_std_n([1.0, 2.0, 3.0]) == (2.0, 1.0, 3)  # sample std (ddof = 1)
    m, sd, n = mean_std_n([4.0, None, float("nan"), 6.0])
    assert (m, n) == (5.0, 2) and sd == pytest.approx(math.sqrt(2.0))
    m, sd, n = mean_std_n([7.0])
    assert m == 7.0 and math.isnan(sd) and n == 1
    m, sd, n = mean_std_n([None, float("nan")])
    assert math.isnan(m) and math.isnan(sd) and n == 0


def test_groups_of_substrate_and_orientation(campaign):
    rows = recording_rows(campaign)
    assert len(rows) == 6
    groups = table(rows)
    assert [(g["substrate"], g["alpha_deg"], g["recordings"]) for g in groups] == \
        [("PDMS", None, 1), ("PLA", 0.0, 3), ("PLA", 90.0, 2)]
    pdms, pla0, pla90 = groups
    assert pla0["beta_max_mean"] == pytest.approx(1.6) and pla0["beta_max_std"] == pytest.approx(0.1)
    assert pla0["beta_max_n"] == 3
    assert pla0["anisotropy_mean"] == pytest.approx(1.3) and pla0["anisotropy_std"] == pytest.approx(0.1)
    assert pla0["beta_x_max_mean"] == pytest.approx(np.mean([b * math.sqrt(a) for b, a in
                                                             ((1.5, 1.2), (1.6, 1.3), (1.7, 1.4))]))
    assert pla0["theta_adv_deg_mean"] == pytest.approx(110.0) and pla0["theta_adv_deg_std"] == pytest.approx(10.0)
    assert pla0["theta_rec_deg_mean"] == pytest.approx(60.0) and pla0["theta_rec_deg_std"] == pytest.approx(0.0)
    assert pla0["t_max_ms_mean"] == pytest.approx(T_MAX_MS) and pla0["t_max_ms_n"] == 3
    assert pla0["delta_V_mean"] == 0.0 and pla0["outcomes"] == "deposition 3"
    assert pla90["beta_max_mean"] == pytest.approx(2.1) and pla90["anisotropy_mean"] == pytest.approx(0.85)
    # the drop that never recedes has no receding angle: n = 1 there, 2 for the advancing one
    assert pla90["theta_rec_deg_n"] == 1 and pla90["theta_adv_deg_n"] == 2
    assert math.isnan(pla90["theta_rec_deg_std"])
    # volumes 3, 5, 3, 5, ... of V_GT = 4 for one drop (mean 4 - 1/7 over 7 frames), exact for the other
    vols = np.resize([3.0, 5.0], 7)
    dv = abs(4.0 - vols.mean()) / 4.0
    assert pla90["delta_V_mean"] == pytest.approx(dv / 2) and pla90["delta_V_std"] == pytest.approx(dv / math.sqrt(2))
    assert pla90["sigma_V_mean"] == pytest.approx(vols.std() / 4.0 / 2)
    assert pdms["recordings"] == 1 and pdms["beta_max_mean"] == pytest.approx(1.9)
    assert math.isnan(pdms["beta_max_std"]) and pdms["beta_max_n"] == 1
    assert list(groups[0]) == table_columns()


def test_several_sessions_pool_into_one_table(campaign, tmp_path):
    (tmp_path / "b").mkdir()
    other = Session.create(tmp_path / "b" / "more.h5")
    add_recording(other, tmp_path / "b", "PLA", 0.0, 1.8, aniso=1.5)
    g = {(x["substrate"], x["alpha_deg"]): x for x in table(recording_rows([campaign, other]))}
    assert g[("PLA", 0.0)]["recordings"] == 4
    assert g[("PLA", 0.0)]["beta_max_mean"] == pytest.approx(np.mean([1.5, 1.6, 1.7, 1.8]))
    assert g[("PLA", 0.0)]["beta_max_std"] == pytest.approx(np.std([1.5, 1.6, 1.7, 1.8], ddof=1))


def test_a_recording_counts_once_per_model(tmp_path):
    s = Session.create(tmp_path / "s.h5")
    rid = add_recording(s, tmp_path, "PLA", 45.0, 1.5)
    add_recording(s, tmp_path, "PLA", 45.0, 1.7, resolution=64, rec_id=rid)   # the same model again
    add_recording(s, tmp_path, "PLA", 45.0, 1.9, variant="E", rec_id=rid)     # another model
    rows = recording_rows(s)
    assert [(r["variant"], r["recording"]) for r in rows] == [("C", rid), ("E", rid)]
    assert rows[0]["other_runs"] and rows[0]["other_runs"] != rows[0]["run"]
    assert rows[0]["run"] == max(rows[0]["run"], rows[0]["other_runs"])  # both complete and whole: the last name
    groups = table(rows)
    assert [(g["variant"], g["recordings"]) for g in groups] == [("C", 1), ("E", 1)]
    assert groups[1]["beta_max_mean"] == pytest.approx(1.9)


def test_csv_round_trip_with_the_csv_module(campaign, tmp_path):
    rows = recording_rows(campaign)
    groups = table(rows)
    paths, note = write_table(groups, rows, tmp_path / "out" / "campaign.csv")
    names = [p.name for p in paths]
    assert names[:3] == ["campaign.csv", "campaign_recordings.csv", "campaign.units.csv"]
    try:
        import pyarrow  # noqa: F401
    except ImportError:
        assert "pyarrow is not installed" in note and len(paths) == 3
    else:
        assert note == "" and names[3:] == ["campaign.parquet", "campaign_recordings.parquet"]
    with open(paths[0], newline="") as fh:
        back = list(csv.DictReader(fh))
    assert list(back[0]) == table_columns() and len(back) == len(groups)
    for g, b in zip(groups, back):
        for c in table_columns():
            v = g[c]
            if isinstance(v, float) and math.isnan(v) or v is None:
                assert b[c] == ""  # missing: an empty field
            elif isinstance(v, float):
                assert float(b[c]) == v  # full precision
            else:
                assert b[c] == str(v)
    with open(paths[1], newline="") as fh:
        recs = list(csv.DictReader(fh))
    assert len(recs) == 6 and {r["substrate"] for r in recs} == {"PLA", "PDMS"}
    assert sorted(float(r["beta_max"]) for r in recs if r["alpha_deg"] == "0.0") == pytest.approx([1.5, 1.6, 1.7])
    with open(paths[2], newline="") as fh:
        units = {(r["file"], r["column"]): r["unit"] for r in csv.DictReader(fh)}
    assert units[("campaign.csv", "t_max_ms_mean")] == "ms" and units[("campaign.csv", "theta_adv_deg_std")] == "deg"
    assert units[("campaign.csv", "beta_max_n")] == "1" and units[("campaign_recordings.csv", "t_max_ms")] == "ms"
    assert set(QUANTITIES) <= {c for f, c in units if f == "campaign_recordings.csv"}


def test_parquet_round_trip(campaign, tmp_path):
    pq = pytest.importorskip("pyarrow.parquet", reason="pyarrow is not installed")
    rows = recording_rows(campaign)
    paths, _ = write_table(table(rows), rows, tmp_path / "campaign.csv")
    t = pq.read_table(paths[3]).to_pylist()
    assert t[1]["beta_max_mean"] == pytest.approx(1.6) and t[0]["beta_max_std"] is None  # NaN: null
    assert t[0]["alpha_deg"] is None and t[1]["beta_max_n"] == 3
    import json

    assert json.loads(pq.read_schema(paths[3]).metadata[b"labkit.units"])["t_max_ms_mean"] == "ms"
    recs = pq.read_table(paths[4]).to_pylist()
    assert len(recs) == 6 and recs[0]["complete"] is True and recs[0]["outcome"] == "deposition"


def test_sessions_without_runs_or_surface_quantities_are_refused(tmp_path):
    s = Session.create(tmp_path / "empty.h5")
    s.add_recording(photron.write(tmp_path / "x", np.full((2, 16, 24), 3000, np.uint16), fps=FPS, bit_depth=12),
                    {"substrate": "PLA", "alpha_deg": 0.0})
    with pytest.raises(SessionError, match="no reconstruction runs; run 'labkit reconstruct'"):
        recording_rows(s)
    s.store_frame("reconstruction/rec_00001/C_old", {"frame": 0, "t_s": 0.0, "ok": True, "reason": "",
                                                     "volume_mm3": 4.0}, {"in_plane_xz": np.zeros((0, 2))})
    with pytest.raises(SessionError, match="hold no surface quantities"):
        recording_rows(s)
    with pytest.raises(SessionError, match="no reconstruction runs named 'nope'"):
        recording_rows(s, run="nope")


def test_report_cli_writes_and_prints_the_table(campaign, tmp_path):
    from click.testing import CliRunner

    from labkit.cli import cli

    out = tmp_path / "tables" / "campaign.csv"
    r = CliRunner().invoke(cli, ["report", str(campaign.path), "--out", str(tmp_path / "rep"), "--table", str(out)],
                           env={"COLUMNS": "250"})
    assert r.exit_code == 0, r.output
    assert out.exists() and (tmp_path / "tables" / "campaign_recordings.csv").exists()
    assert "1.600±0.100 (3)" in r.output and "110.0±10.0 (3)" in r.output and str(out) in r.output
    empty = Session.create(tmp_path / "empty.h5")
    r = CliRunner().invoke(cli, ["report", str(empty.path), "--table", str(tmp_path / "t.csv")])
    assert r.exit_code != 0 and "no reconstruction runs" in str(r.exception or r.output)
    assert not (tmp_path / "t.csv").exists()


def test_html_page_has_the_table_and_the_orientation_comparison(campaign, tmp_path):
    pytest.importorskip("plotly", reason="plotly is not installed (pip install labkit[report])")
    import re

    import plotly.graph_objects as go

    from labkit.campaign.html import _campaign_table, _orientation_figure, write_html

    text = write_html([campaign], tmp_path / "campaign.html").read_text()
    markup = re.sub(r"<script[^>]*>.*?</script>", "", text, flags=re.S)
    assert "Spreading and contact angles per substrate and orientation" in markup
    assert "<td>1.600 ± 0.100 (3)</td>" in markup and "<td>60.0 ± n/a (1)</td>" in markup
    assert "comparison across orientations" in markup and "unknown orientation are in the table" in markup
    groups = table(recording_rows(campaign))
    fig = _orientation_figure(go, groups)
    traces = {(t.name, t.xaxis): t for t in fig.data}
    assert set(traces) == {("PLA", "x"), ("PLA", "x2")}  # PDMS has no known orientation: not plotted
    beta, aniso = traces[("PLA", "x")], traces[("PLA", "x2")]
    assert list(beta.x) == [0.0, 90.0] and list(beta.y) == pytest.approx([1.6, 2.1])
    assert list(beta.error_y.array) == pytest.approx([0.1, math.sqrt(0.02)])
    assert list(aniso.y) == pytest.approx([1.3, 0.85]) and list(aniso.error_y.array) == pytest.approx([0.1, 0.05 * math.sqrt(2)])
    hostile = {**groups[0], "substrate": "<img src=x onerror=alert(1)>", "outcomes": "<b>1</b>"}
    cell = _campaign_table([hostile])
    assert "<img" not in cell and "&lt;img src=x onerror=alert(1)&gt;" in cell and "&lt;b&gt;1&lt;/b&gt;" in cell


def test_html_section_says_why_there_is_no_table(tmp_path):
    pytest.importorskip("plotly", reason="plotly is not installed (pip install labkit[report])")
    from labkit.campaign.html import _campaign_section, _Figures

    s = Session.create(tmp_path / "old.h5")
    s.add_recording(photron.write(tmp_path / "x", np.full((2, 16, 24), 3000, np.uint16), fps=FPS, bit_depth=12))
    s.store_frame("reconstruction/rec_00001/C_old", {"frame": 0, "t_s": 0.0, "ok": True, "reason": "",
                                                     "volume_mm3": 4.0}, {"in_plane_xz": np.zeros((0, 2))})
    parts = _campaign_section(None, _Figures(), [s], None)
    assert len(parts) == 2 and "hold no surface quantities" in parts[1]
