"""Figure sheets (labkit.campaign.sheets): the frames a sheet shows, its size, the contour drawn in
the camera frames' pixels where the run has a crop geometry (and not where it has none), and
`labkit report --sheets`."""

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))
from test_campaign_tables import CONTACT, FPS, GEOM, PEAK, add_recording  # noqa: E402

from labkit.campaign.sheets import DPI, _pick_frames, _rows, figure_sheet, write_sheets  # noqa: E402
from labkit.errors import SessionError  # noqa: E402
from labkit.io.session import Session  # noqa: E402

cv2 = pytest.importorskip("cv2")


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("sheets")
    s = Session.create(tmp / "s.h5")
    add_recording(s, tmp, "PLA", 45.0, 1.6, aniso=1.2, camera=True)
    add_recording(s, tmp, "PLA", 45.0, 1.4, camera=True, geometry=False)  # a run without crop geometry
    return s


def _run(s, rid):
    from labkit.analysis.runs import runs_of

    return runs_of(s, rid)[0]


def _orange(img_bgr):
    """Mask of the contour's colour (#ffb000) in a BGR image."""
    b, g, r = (img_bgr[..., i].astype(int) for i in range(3))
    return (r > 220) & (g > 150) & (g < 200) & (b < 60)


def test_the_frames_shown_are_contact_peak_and_last(session):
    d = _rows(session, "rec_00001", _run(session, "rec_00001"))
    assert list(d["frame"][_pick_frames(d, 3)]) == [CONTACT, PEAK, 7]
    assert d["t_ms"][_pick_frames(d, 3)] == pytest.approx([0.0, (PEAK - CONTACT) / FPS * 1e3, 0.6])
    assert len(_pick_frames(d, 5)) == 5 and len(_pick_frames(d, 1)) == 1


def test_sheet_size_and_the_contour_over_the_frames(session, tmp_path):
    p = figure_sheet(session, "rec_00001", _run(session, "rec_00001"), tmp_path / "a.png")
    img = cv2.imread(str(p))
    assert img.shape[:2] == (7 * DPI, 11 * DPI)
    h = img.shape[0]
    bottom, top = _orange(img[h // 2:]), _orange(img[: h // 2])
    assert bottom.sum() > 200 and top.sum() < bottom.sum() / 10  # the contours are in the frames' row
    # the contour of the peak frame (the middle panel) is the widest: a half circle of 1.6 mm
    cols = np.flatnonzero(bottom.any(axis=0))
    third = img.shape[1] // 3
    widths = [np.ptp(cols[(cols >= k * third) & (cols < (k + 1) * third)]) for k in range(3)]
    assert widths[1] > widths[0] and widths[1] > widths[2]
    # 2 * 1.6 mm / 0.04 mm per px = 80 frame px across; the panel shows 128 frame px
    panel = np.flatnonzero((img[h // 2:, third:2 * third] < 40).all(axis=2).any(axis=0))  # the dark substrate
    assert widths[1] / np.ptp(panel) == pytest.approx(80 / 128, rel=0.15)
    assert 2 * 1.6 / GEOM["mm_per_px"] == pytest.approx(80)


def test_sheet_of_a_run_without_geometry_has_no_contour(session, tmp_path):
    p = figure_sheet(session, "rec_00002", _run(session, "rec_00002"), tmp_path / "b.png")
    img = cv2.imread(str(p))
    assert _orange(img).sum() == 0
    h, third = img.shape[0], img.shape[1] // 3
    assert (img[h // 2:, third:2 * third] < 40).all(axis=2).sum() > 1000  # the frames are drawn all the same


def test_write_sheets_names_and_refusal(session, tmp_path):
    paths = write_sheets(session, tmp_path / "sheets")
    assert [p.name.split("_C_")[0] for p in paths] == ["s_rec_00001", "s_rec_00002"]
    assert all(p.stat().st_size > 10000 for p in paths)
    empty = Session.create(tmp_path / "empty.h5")
    with pytest.raises(SessionError, match="no reconstruction runs to draw"):
        write_sheets(empty, tmp_path / "none")


def test_report_sheets_option(session, tmp_path):
    from click.testing import CliRunner

    from labkit.cli import cli

    r = CliRunner().invoke(cli, ["report", str(session.path), "--out", str(tmp_path / "rep"),
                                 "--sheets", str(tmp_path / "sheets")], terminal_width=200)
    assert r.exit_code == 0, r.output
    assert "2 figure sheets in" in r.output
    assert sorted(p.name.split("_C_")[0] for p in (tmp_path / "sheets").glob("*.png")) == ["s_rec_00001", "s_rec_00002"]
    (tmp_path / "file").write_text("x")
    r = CliRunner().invoke(cli, ["report", str(session.path), "--out", str(tmp_path / "rep"),
                                 "--sheets", str(tmp_path / "file")])
    assert r.exit_code != 0 and "--sheets" in r.output and "is a file" in r.output
