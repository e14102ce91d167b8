"""The offline HTML campaign report: content, completeness, and a real headless Chromium loading it."""

import os
import re
import shutil

import numpy as np
import pytest

pytest.importorskip("plotly", reason="plotly is not installed (pip install labkit[report])")

import trimesh  # noqa: E402

from labkit.campaign.html import write_html  # noqa: E402
from labkit.analysis.runs import write_summary  # noqa: E402
from labkit.io import photron  # noqa: E402
from labkit.io.session import Session  # noqa: E402
from labkit.recon.infer import contours  # noqa: E402

GEOM = {"axis_col": 64.0, "row0": 80.0, "slope": 0.0, "mm_per_px": 0.04}
N = 6


def _frames():
    """Camera frames drawn with a few lines of numpy: a dark disk (the drop) above a dark substrate."""
    rows, cols = np.mgrid[0:96, 0:128]
    out = np.full((N, 96, 128), 3000, np.uint16)
    for k in range(N):
        r = 20 + 2 * k
        out[k][(rows - (80 - r)) ** 2 + (cols - 64) ** 2 < r ** 2] = 300
        out[k][80:] = 200
    return out


def _session(tmp_path, drop_contours_of=None, name="s.h5"):
    hp = photron.write(tmp_path / "drop", _frames(), fps=10000, bit_depth=12)
    s = Session.create(tmp_path / name)
    rid, _ = s.add_recording(hp, {"substrate": "PDMS", "alpha_deg": 45.0})
    s.write_group(f"measurements/{rid}", {"beta": np.array([[2, 1.0], [3, 1.2], [4, 1.4], [5, 1.5]]),
                                          "contact_angles_deg": np.array([[2, 150, 148], [3, 120, 121], [4, 95, 97],
                                                                          [5, 80, 82]])},
                  {"V_GT_mm3": 4.19, "V_GT_std_mm3": 0.05, "contact_frame": 2})
    where = f"reconstruction/{rid}/C_test_r32"
    (tmp_path / "meshes").mkdir()
    for k in range(N):
        t = (k - 2) / 10000
        if k == 0:
            s.store_frame(where, {"frame": k, "t_s": t, "ok": False, "reason": "no drop in the view",
                                  "volume_mm3": np.nan, "iou": np.nan, "seconds": 0.01})
            continue
        mesh = trimesh.creation.icosphere(3, radius=1.0)
        mesh.apply_scale([1.0 + 0.1 * k, 1.0 + 0.1 * k, 1.0 / (1.0 + 0.2 * k)])
        mesh.apply_translation([0, 0, mesh.bounds[1][2] * 0 - mesh.bounds[0][2]])
        p = tmp_path / "meshes" / f"frame_{k:05d}.ply"
        mesh.export(p)
        s.store_frame(where, {"frame": k, "t_s": t, "ok": True, "reason": "", "volume_mm3": float(mesh.volume),
                              "iou": 0.9, "seconds": 0.5},
                      # no contours: the partial frame a kill between row and contours left in format 1
                      None if k == drop_contours_of else contours(mesh), mesh=p,
                      run_attrs={"variant": "C", "geometry": GEOM, "frames_requested": [0, N], "V_GT_mm3": 4.19})
    write_summary(s, where)
    return s


def test_page_is_self_contained_and_complete(tmp_path):
    s = _session(tmp_path)
    out = write_html([s], tmp_path / "report.html")
    text = out.read_text()
    assert text.startswith("<!DOCTYPE html>") and text.count("<html") == 1
    assert "plotly.js v" in text or "Plotly" in text  # the library inline
    assert not re.search(r'<script[^>]+src=', text)  # nothing fetched at view time
    markup = re.sub(r"<script[^>]*>.*?</script>", "", text, flags=re.S)  # plotly.js holds URLs in strings
    assert not re.search(r'(src|href)="https?://', markup)
    assert "PDMS" in markup and "complete" in markup and "incomplete" not in markup
    assert "no drop in the view" in markup  # flagged frame with its reason
    assert text.count('<img alt="frame') == N - 1 and "data:image/png;base64," in text
    assert "surface3d" in text


def test_incomplete_run_is_not_presented_as_complete(tmp_path):
    s = _session(tmp_path, drop_contours_of=3)
    text = write_html([s], tmp_path / "report.html").read_text()
    markup = re.sub(r"<script[^>]*>.*?</script>", "", text, flags=re.S)
    assert "incomplete: 5 of 6 frames stored, 1 partial" in markup and "1 incomplete" in markup


def test_report_cli_writes_html_and_strict_json(tmp_path):
    import json

    from click.testing import CliRunner

    from labkit.cli import cli

    s = _session(tmp_path)
    r = CliRunner().invoke(cli, ["report", str(s.path), "--out", str(tmp_path / "rep"), "--html",
                                 str(tmp_path / "campaign.html")])
    assert r.exit_code == 0, r.output
    assert (tmp_path / "campaign.html").stat().st_size > 1e6 and "some runs are incomplete" not in r.output
    rows = json.loads((tmp_path / "rep" / "report_recordings.json").read_text())  # strict: NaN became null
    assert rows[0]["complete"] is True
    s2 = Session.create(tmp_path / "nan.h5")
    s2.add_recording(photron.write(tmp_path / "x", _frames(), fps=10000, bit_depth=12))  # alpha unknown: NaN
    r = CliRunner().invoke(cli, ["session", "list", str(s2.path), "--json"])
    assert r.exit_code == 0 and "NaN" not in r.output and json.loads(r.output)[0]["alpha_deg"] is None


def _browser():
    # CI sets LABKIT_REQUIRE_BROWSER (.ci/run installs Chromium): there a missing browser fails the test.
    missing = pytest.fail if os.environ.get("LABKIT_REQUIRE_BROWSER") else pytest.skip
    exe = shutil.which("chromium") or shutil.which("chromium-browser")
    if exe is None:
        missing("Chromium is not installed (apt-get install chromium; .ci/run installs it)")
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        missing("playwright is not installed (pip install labkit[test])")
    return exe, sync_playwright


def _bluish(png: bytes) -> float:
    """Fraction of pixels that are the surface's blue (the scene background and grid are grey/white)."""
    import cv2

    im = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR).astype(int)  # BGR
    return float(((im[..., 0] - im[..., 2]) > 50).mean())


def test_page_in_headless_chromium(tmp_path):
    exe, sync_playwright = _browser()
    s = _session(tmp_path)
    out = write_html([s], tmp_path / "report.html")
    problems, remote = [], []
    args = ["--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run", "--disable-background-networking",
            "--disable-component-update", "--disable-sync", "--enable-unsafe-swiftshader"]
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=exe, args=args)
        try:
            page = browser.new_page(viewport={"width": 1280, "height": 900})
            page.on("console", lambda m: problems.append(m.text) if m.type == "error" else None)
            page.on("pageerror", lambda e: problems.append(str(e)))
            page.on("request", lambda r: remote.append(r.url) if not r.url.startswith(("file:", "data:", "blob:"))
                    else None)
            page.goto(out.as_uri(), wait_until="load")
            page.wait_for_function("document.querySelectorAll('.surface3d canvas').length > 0", timeout=60000)
            view = page.locator(".surface3d").first
            view.scroll_into_view_if_needed()
            page.wait_for_timeout(1000)
            first = view.screenshot(path=str(tmp_path / "surface_first.png"))
            # the time slider: jump to the last frame and the surface must change
            page.evaluate("""() => { const g = document.querySelector('.surface3d .js-plotly-plot');
                                     const names = g._transitionData._frames.map(f => f.name);
                                     return Plotly.animate(g, [names[names.length - 1]],
                                         {mode: 'immediate', frame: {duration: 0, redraw: true}}); }""")
            page.wait_for_timeout(1000)
            last = view.screenshot(path=str(tmp_path / "surface_last.png"))
        finally:
            browser.close()
    assert not problems, problems
    assert not remote, remote
    assert _bluish(first) > 0.005 and _bluish(last) > 0.005  # the surface is drawn, not a blank canvas
    import cv2

    a = cv2.imdecode(np.frombuffer(first, np.uint8), cv2.IMREAD_GRAYSCALE).astype(int)
    b = cv2.imdecode(np.frombuffer(last, np.uint8), cv2.IMREAD_GRAYSCALE).astype(int)
    assert a.shape == b.shape and (np.abs(a - b) > 30).mean() > 0.002  # another time step, another surface
