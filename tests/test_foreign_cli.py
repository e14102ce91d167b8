"""The CLI on frames nobody rendered for labkit: image folders, mirror substrates, liquids, mono exports."""

import json

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

from labkit.cli import cli
from labkit.errors import LabkitError
from labkit.io import photron
from labkit.io.session import Session

from test_foreign import draw


def _mirror_folder(tmp_path, name="mirror_run"):
    """A drop falling onto a mirror (its reflection below row 150.3), as 8-bit PNG frames; D0 1 mm at 0.02 mm/px."""
    d = tmp_path / name
    d.mkdir()
    line = 150.3
    R = 25.0
    for i, cy in enumerate([-60.0, 60.0, 80.0, 95.0, 110.0, 124.0, line - 0.6 * R]):
        img = draw(H=200, W=240, line=line, centre=(120.3, cy), a=R, b=R, bg=210.0, dark=8.0, substrate="mirror")
        cv2.imwrite(str(d / f"frame_{i:03d}.png"), np.round(img).astype(np.uint8))
    return d, line


def test_ingest_refuses_a_folder_it_cannot_read(tmp_path):
    s = tmp_path / "s.h5"
    Session.create(s)
    empty = tmp_path / "nothing"
    empty.mkdir()
    (empty / "readme.txt").write_text("no frames")
    r = CliRunner().invoke(cli, ["session", "ingest", str(s), str(empty)])
    assert r.exit_code != 0 and isinstance(r.exception, LabkitError) and "holds no recording labkit reads" in str(r.exception)
    d, _ = _mirror_folder(tmp_path)
    r = CliRunner().invoke(cli, ["session", "ingest", str(s), str(d)])
    assert isinstance(r.exception, LabkitError) and "frame rate" in str(r.exception)
    r = CliRunner().invoke(cli, ["session", "ingest", str(s), str(d), "--fps", "4000", "--mm-per-px", "0.02"])
    assert r.exit_code == 0, r.output
    assert "added rec_00001" in r.output
    recs = Session(s).recordings()
    assert len(recs) == 1 and recs[0]["header"]["fps"] == 4000
    again = CliRunner().invoke(cli, ["session", "ingest", str(s), str(d)])  # the sidecar remembers fps
    assert again.exit_code == 0 and "already registered" in again.output


def test_mirror_sequence_reconstructs_with_no_options(tmp_path):
    d, line = _mirror_folder(tmp_path)
    out = tmp_path / "out"
    r = CliRunner().invoke(cli, ["measure", str(d), "--fps", "4000", "--mm-per-px", "0.02", "--out", str(out), "--json"])
    assert r.exit_code == 0, r.output
    m = json.loads(r.output)["rec_00001"]
    assert m["substrate_line"]["kind"] == "mirror"
    assert abs(m["substrate_line"]["intercept"] - line) < 0.5
    assert m["V_GT_mm3"] == pytest.approx(4 / 3 * np.pi * 0.5 ** 3, rel=0.03)
    r = CliRunner().invoke(cli, ["reconstruct", str(out / "session.h5"), "--model", "bundled-E", "--resolution", "32",
                                 "--frames", "1:4", "--json"])
    assert r.exit_code == 0, r.output
    summ = json.loads(r.stdout)["rec_00001"]
    assert summ["variant"] == "E" and summ["reconstructed"] >= 1
    assert summ["setup"]["view"]["fov_mm"] == pytest.approx(4.8 * 1.0 / 2.1, rel=0.05)  # scale-free view
    _, attrs = Session(out / "session.h5").read_group(f"reconstruction/rec_00001/{summ['run']}")
    assert attrs["setup"]["substrate_line"]["kind"] == "mirror"


def test_liquid_and_substrate_overrides_are_stored(tmp_path):
    d, line = _mirror_folder(tmp_path)
    out = tmp_path / "o"
    r = CliRunner().invoke(cli, ["measure", str(d), "--fps", "4000", "--mm-per-px", "0.02", "--out", str(out),
                                 "--liquid", "ethanol", "--line-row", str(line), "--json"])
    assert r.exit_code == 0, r.output
    m = json.loads(r.output)["rec_00001"]
    assert m["liquid"]["name"] == "ethanol" and m["substrate_line"]["kind"] == "manual"
    s = out / "session.h5"
    r = CliRunner().invoke(cli, ["measure", str(s), "--json"])  # no options: the stored ones
    m2 = json.loads(r.output)["rec_00001"]
    assert m2["liquid"]["name"] == "ethanol" and m2["substrate_line"]["intercept"] == pytest.approx(line)
    assert m2["We"] == pytest.approx(m["We"])
    r = CliRunner().invoke(cli, ["measure", str(s), "--liquid", "honey"])
    assert isinstance(r.exception, LabkitError) and "not a preset" in str(r.exception)
    r = CliRunner().invoke(cli, ["measure", str(s), "--rho", "1000"])  # a custom liquid needs all three
    assert isinstance(r.exception, LabkitError) and "missing: sigma, mu" in str(r.exception)
    r = CliRunner().invoke(cli, ["measure", str(s), "--liquid", "water", "--rho", "1000", "--json"])
    assert r.exit_code == 0 and json.loads(r.output)["rec_00001"]["liquid"]["rho"] == 1000


def test_c_on_a_mono_export_is_refused_with_the_reason(tmp_path):
    frames = [draw(H=120, W=160, line=100.0, centre=(80, cy), a=15, b=15, bg=3000, dark=40) for cy in (-50, 40, 60, 80)]
    hp = photron.write(tmp_path / "mono", np.round(np.stack(frames)).astype(np.uint16), fps=1000, bit_depth=12)
    r = CliRunner().invoke(cli, ["reconstruct", str(hp), "--variant", "C", "--mm-per-px", "0.05",
                                 "--resolution", "32", "--out", str(tmp_path / "r")])
    assert isinstance(r.exception, LabkitError) and "a glare-points (C) model reads colour frames" in str(r.exception)
