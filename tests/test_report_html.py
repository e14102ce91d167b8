"""The offline HTML campaign report: content, completeness, a real headless Chromium loading it, and
a page built from a hostile session (markup in every stored string) that shows it as text and runs
nothing of it."""

import base64
import contextlib
import hashlib
import html.parser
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


def _session(tmp_path, drop_contours_of=None, name="s.h5", substrate="PDMS", reason="no drop in the view",
             run="C_test_r32", export="drop", rec_id=None, requested=N):
    """A session with one recording and one run of N frames (frame 0 flagged with `reason`) of the
    `requested` ones; `rec_id` renames the recording's groups afterwards (labkit names recordings
    rec_NNNNN itself)."""
    hp = photron.write(tmp_path / export, _frames(), fps=10000, bit_depth=12)
    s = Session.create(tmp_path / name)
    rid, _ = s.add_recording(hp, {"substrate": substrate, "alpha_deg": 45.0})
    s.write_group(f"measurements/{rid}", {"beta": np.array([[2, 1.0], [3, 1.2], [4, 1.4], [5, 1.5]]),
                                          "contact_angles_deg": np.array([[2, 150, 148], [3, 120, 121], [4, 95, 97],
                                                                          [5, 80, 82]])},
                  {"V_GT_mm3": 4.19, "V_GT_std_mm3": 0.05, "contact_frame": 2})
    where = f"reconstruction/{rid}/{run}"
    (tmp_path / "meshes").mkdir()
    for k in range(N):
        t = (k - 2) / 10000
        if k == 0:
            s.store_frame(where, {"frame": k, "t_s": t, "ok": False, "reason": reason,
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
                      run_attrs={"variant": "C", "geometry": GEOM, "frames_requested": [0, requested],
                                 "V_GT_mm3": 4.19})
    write_summary(s, where)
    if rec_id is not None:
        with s.transaction() as f:
            for top in ("recordings", "measurements", "reconstruction"):
                f.move(f"{top}/{rid}", f"{top}/{rec_id}")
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


def test_run_with_missing_frames_is_incomplete(tmp_path):
    s = _session(tmp_path, requested=N + 4)  # 4 requested frames never stored (an interrupted run)
    text = write_html([s], tmp_path / "report.html").read_text()
    markup = re.sub(r"<script[^>]*>.*?</script>", "", text, flags=re.S)
    assert f"incomplete: {N} of {N + 4} frames stored" in markup and "1 incomplete" in markup
    assert '<span class="good">complete</span>' not in markup


def test_page_times_and_volumes(tmp_path):
    """One time label on the whole page (the contact frame is known), V_GT with its std in
    significant digits."""
    text = write_html([_session(tmp_path)], tmp_path / "report.html").read_text()
    assert "t after contact (ms)" in text and "t after trigger" not in text and '"t (ms)"' not in text
    markup = re.sub(r"<script[^>]*>.*?</script>", "", text, flags=re.S)
    assert "V_GT 4.190 uL (std 0.050 uL)" in markup and "t after contact = 0.000 ms" in markup


def test_decimation_keeps_the_surface():
    """Vertex clustering: within the face budget, no hole (area and volume of the sphere kept), the
    same extent; a small mesh passes unchanged."""
    from labkit.campaign.html import decimate

    m = trimesh.creation.icosphere(5, radius=1.5)  # 20480 faces
    v, f = decimate(m.vertices, m.faces, 4000)
    d = trimesh.Trimesh(v, f, process=False)
    assert 2000 < len(f) <= 4000
    assert d.area / m.area == pytest.approx(1.0, abs=0.01) and d.volume / m.volume == pytest.approx(1.0, abs=0.01)
    assert np.linalg.norm(v, axis=1) == pytest.approx(1.5, abs=0.01)
    v2, f2 = decimate(m.vertices, m.faces, 30000)
    assert len(f2) == len(m.faces) and np.array_equal(v2, m.vertices)


def test_scale_bar_length_and_label():
    """The bar is a round length near a quarter of the width and drawn that many pixels long."""
    from labkit.campaign.html import scale_bar

    img = np.zeros((240, 256, 3), np.uint8)
    assert scale_bar(img, 0.02) == 1.0  # a quarter of 256 px x 0.02 mm = 1.28 mm -> 1 mm
    white = (img == 255).all(axis=2)
    row = np.flatnonzero(white.sum(axis=1) > 30)[0]
    assert white[row].sum() == pytest.approx(1.0 / 0.02, abs=2)
    assert scale_bar(np.zeros((240, 256, 3), np.uint8), 0.004) == 0.2  # 0.256 mm -> 0.2 mm


def test_3d_view_has_a_substrate_plane_and_the_strip_a_legend(tmp_path):
    text = write_html([_session(tmp_path)], tmp_path / "report.html").read_text()
    assert text.count('"name":"substrate (z = 0)"') == 1  # once: the slider's frames replace the surface only
    markup = re.sub(r"<script[^>]*>.*?</script>", "", text, flags=re.S)
    assert "in-plane contour" in markup and "white bar: 1 mm" in markup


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


_ARGS = ["--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run", "--disable-background-networking",
         "--disable-component-update", "--disable-sync", "--enable-unsafe-swiftshader"]


@contextlib.contextmanager
def _chromium():
    exe, sync_playwright = _browser()
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=exe, args=_ARGS)
        try:
            yield browser
        finally:
            browser.close()


def _open(browser, out, problems, remote):
    """Load the page `out`; console errors, page errors and CSP violations go to `problems`,
    requests for anything but the file itself and data:/blob: URIs to `remote`. Returns the page
    once the 3D view has its canvas (plotly.js ran and drew the figures)."""
    page = browser.new_page(viewport={"width": 1280, "height": 900})
    page.on("console", lambda m: problems.append(m.text) if m.type == "error" else None)
    page.on("pageerror", lambda e: problems.append(str(e)))
    page.on("request", lambda r: remote.append(r.url) if not r.url.startswith(("file:", "data:", "blob:"))
            else None)
    page.add_init_script("""window.__violations = [];
        document.addEventListener('securitypolicyviolation',
            e => window.__violations.push(e.violatedDirective + ' ' + e.blockedURI));""")
    page.goto(out.as_uri(), wait_until="load")
    page.wait_for_function("document.querySelectorAll('.surface3d canvas').length > 0", timeout=60000)
    return page


def _surface_shot(page, path):
    view = page.locator(".surface3d").first
    view.scroll_into_view_if_needed()
    page.wait_for_timeout(1000)
    return view.screenshot(path=str(path))


def test_page_in_headless_chromium(tmp_path):
    s = _session(tmp_path)
    out = write_html([s], tmp_path / "report.html")
    problems, remote = [], []
    with _chromium() as browser:
        page = _open(browser, out, problems, remote)
        first = _surface_shot(page, tmp_path / "surface_first.png")
        # the time slider: jump to the last frame and the surface must change
        page.evaluate("""() => { const g = document.querySelector('.surface3d .js-plotly-plot');
                                 const names = g._transitionData._frames.map(f => f.name);
                                 return Plotly.animate(g, [names[names.length - 1]],
                                     {mode: 'immediate', frame: {duration: 0, redraw: true}}); }""")
        page.wait_for_timeout(1000)
        last = page.locator(".surface3d").first.screenshot(path=str(tmp_path / "surface_last.png"))
        violations = page.evaluate("window.__violations")
        # the slider's tick labels (and its current value) lie inside the figure, none clipped at an end
        box, labels = page.evaluate("""() => {
            const g = document.querySelector('.surface3d .js-plotly-plot').getBoundingClientRect();
            const ls = [...document.querySelectorAll('.surface3d .slider-label')].map(e => e.getBoundingClientRect());
            return [[g.left, g.right], ls.map(l => [l.left, l.right])]; }""")
        # the beta and contact-angle panels have a legend each
        legends = page.evaluate("""() => [...document.querySelectorAll('.js-plotly-plot')].map(
            g => [...g.querySelectorAll('.infolayer > g')].filter(e => /^legend\\d*$/.test(e.getAttribute('class')))
                                                       .length)""")
    assert not problems, problems
    assert not remote, remote
    assert not violations, violations  # plotly.js renders under the policy (no eval, no remote source)
    assert len(labels) >= N - 1 and all(box[0] <= a and b <= box[1] for a, b in labels), (box, labels)
    assert legends[1] == 2, legends  # [volume, beta and angles, surface]
    assert _bluish(first) > 0.005 and _bluish(last) > 0.005  # the surface is drawn, not a blank canvas
    import cv2

    a = cv2.imdecode(np.frombuffer(first, np.uint8), cv2.IMREAD_GRAYSCALE).astype(int)
    b = cv2.imdecode(np.frombuffer(last, np.uint8), cv2.IMREAD_GRAYSCALE).astype(int)
    assert a.shape == b.shape and (np.abs(a - b) > 30).mean() > 0.002  # another time step, another surface


# ------------------------------------------------------------------ hostile strings and the policy
# Markup that runs a script when it is parsed as HTML; an HDF5 name cannot hold "/", so the
# recording id, run name and file names carry the first, the attributes both.
IMG = '<img src=x onerror="window.__pwned=1">'
CLOSE = '</script><script>window.__pwned=2</script>'
HOSTILE = CLOSE + IMG + "'&\""
SESSION_NAME = "<b onmouseover=window.__pwned=4>s.h5"
EXPORT = '<svg onload="__pwned=3">'  # no dot: the export's stem is its header's file name'


def _hostile(tmp_path):
    s = _session(tmp_path, name=SESSION_NAME, substrate=HOSTILE, reason=HOSTILE, run=IMG, export=EXPORT,
                 rec_id=IMG)
    assert s.recordings()[0]["id"] == IMG and s.recordings()[0]["substrate"] == HOSTILE
    return write_html([s], tmp_path / "report.html")


class _Scripts(html.parser.HTMLParser):
    """The page's <script> elements (their attributes and exact text) and its <meta> elements,
    read with the standard library's HTML tokenizer (script content is raw text there too)."""

    def __init__(self):
        super().__init__(convert_charrefs=True)
        self.scripts, self.metas, self.head_tags, self._in, self._head = [], [], [], None, False

    def handle_starttag(self, tag, attrs):
        if tag == "head":
            self._head = True
        elif self._head:
            self.head_tags.append(tag)
        if tag == "script":
            self.scripts.append([dict(attrs), ""])
            self._in = self.scripts[-1]
        if tag == "meta":
            self.metas.append(dict(attrs))

    def handle_endtag(self, tag):
        if tag == "script":
            self._in = None
        if tag == "head":
            self._head = False

    def handle_data(self, data):
        if self._in is not None:
            self._in[1] += data


def _policy(text):
    p = _Scripts()
    p.feed(text)
    csp = [m["content"] for m in p.metas if m.get("http-equiv", "").lower() == "content-security-policy"]
    assert len(csp) == 1, csp
    directives = {d.split()[0]: d.split()[1:] for d in csp[0].split(";") if d.strip()}
    return p, directives


def test_hostile_strings_are_shown_as_text(tmp_path):
    text = _hostile(tmp_path).read_text()
    for raw in (IMG, CLOSE, EXPORT, "<b onmouseover", "<script>window.__pwned", "onerror=\"window",
                "</script><script>window"):
        assert raw not in text, raw
    markup = re.sub(r"<script[^>]*>.*?</script>", "", text, flags=re.S)
    esc = "&lt;img src=x onerror=&#34;window.__pwned=1&#34;&gt;"
    assert f"&lt;b onmouseover=window.__pwned=4&gt;s.h5 / {esc} (" in markup  # session file name, recording id
    assert f"run {esc};" in markup
    assert "&lt;/script&gt;&lt;script&gt;window.__pwned=2&lt;/script&gt;" + esc + "&#x27;&amp;&#34;" in markup
    assert "&lt;svg onload=&#34;__pwned=3&#34;&gt;.cihx" in markup  # the export's file name
    assert re.findall(r"<img\b[^>]*>", markup) == re.findall(r'<img alt="frame \d+" src="data:image/png;base64,'
                                                             r'[A-Za-z0-9+/=]+">', markup)
    assert len(re.findall(r"<img\b", markup)) == N - 1  # the strip is still there
    p, _ = _policy(text)
    # the hostile strings reach scripts only inside a figure's JSON, with < and > as \\u003c, \\u003e
    carriers = [body for _, body in p.scripts if "__pwned" in body]
    assert carriers and all("Plotly.newPlot" in b and "<" not in b and "\\u003c" in b for b in carriers)


def test_policy_lists_exactly_the_inline_scripts(tmp_path):
    text = _hostile(tmp_path).read_text()
    p, d = _policy(text)
    assert p.head_tags[:2] == ["meta", "meta"] and p.metas[0] == {"charset": "utf-8"}  # the policy before the rest
    assert p.metas[1]["http-equiv"] == "Content-Security-Policy"
    assert d["default-src"] == ["'none'"] and d["img-src"] == ["data:"] and d["style-src"] == ["'unsafe-inline'"]
    assert len(p.scripts) >= 4 and not any("src" in attrs for attrs, _ in p.scripts)
    want = {"'sha256-" + base64.b64encode(hashlib.sha256(body.encode()).digest()).decode() + "'"
            for _, body in p.scripts}
    assert set(d["script-src"]) == want  # no 'unsafe-inline', 'unsafe-eval', host or scheme source
    assert not re.search(r"https?:|\*", ";".join(" ".join(v) for v in d.values()))


def test_hostile_page_runs_nothing_in_chromium(tmp_path):
    out = _hostile(tmp_path)
    problems, remote = [], []
    with _chromium() as browser:
        page = _open(browser, out, problems, remote)
        page.hover("h2 >> nth=1")  # the session file name's onmouseover, were it markup
        page.wait_for_timeout(500)
        pwned = page.evaluate("typeof window.__pwned")
        shown = page.inner_text("body")
        violations = page.evaluate("window.__violations")
        shot = _surface_shot(page, tmp_path / "surface.png")
    assert pwned == "undefined"
    assert IMG in shown and HOSTILE in shown and SESSION_NAME in shown and EXPORT in shown  # as text
    assert not problems and not violations, (problems, violations)  # nothing needed blocking: all escaped
    assert not remote, remote
    assert _bluish(shot) > 0.005  # the plots rendered


def test_policy_blocks_markup_that_escaping_missed(tmp_path):
    """Markup planted in the written page (as a missed escape would leave it) does not run, and the
    page's own scripts still do."""
    out = write_html([_session(tmp_path)], tmp_path / "report.html")
    planted = (IMG + CLOSE.split("</script>", 1)[1] + '<a id=planted href="javascript:window.__pwned=5">x</a>'
               + "<iframe srcdoc=\"<script>parent.__pwned=6</script>\"></iframe>")
    text = out.read_text()
    out.write_text(text.replace("<h1>", planted + "<h1>", 1))
    problems, remote = [], []
    with _chromium() as browser:
        page = _open(browser, out, problems, remote)
        page.click("#planted")
        page.wait_for_timeout(500)
        pwned = page.evaluate("typeof window.__pwned")
        violations = page.evaluate("window.__violations")
        shot = _surface_shot(page, tmp_path / "surface.png")
    assert pwned == "undefined"
    blocked = " ".join(violations + problems)
    assert "script-src" in blocked and ("img-src" in blocked or "onerror" in blocked), (violations, problems)
    assert not remote, remote
    assert _bluish(shot) > 0.005  # the page's own scripts ran and drew the surface
