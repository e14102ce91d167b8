"""The one time axis (t = 0 at the measured contact frame, for exports and image folders alike)
and the volume units, in the PNG plots' data and in the HTML page's figure data."""

import base64
import json
import math
import re

import cv2
import numpy as np
import pytest

from labkit.analysis.runs import write_summary
from labkit.io import images
from labkit.io.session import Session
from labkit.plotting import (NO_CONTACT_NOTE, T_AFTER_CONTACT, T_AFTER_TRIGGER, contour_plot, time_after_contact_ms,
                             volume_data, volume_plot, volume_text)

FPS = 12000.0
N = 6
CONTACT = 3
RUN = "C_test_r32"
GEOM = {"axis_col": 64.0, "row0": 80.0, "slope": 0.0, "mm_per_px": 0.04}


def test_time_after_contact_ms():
    t, label = time_after_contact_ms(np.arange(5), 2, 10000.0)
    assert label == T_AFTER_CONTACT and np.allclose(t, [-0.2, -0.1, 0.0, 0.1, 0.2])
    t, label = time_after_contact_ms(np.arange(3), None, 10000.0, trigger_index=1)
    assert label == T_AFTER_TRIGGER and np.allclose(t, [-0.1, 0.0, 0.1])
    t, label = time_after_contact_ms(np.arange(3), -1, 10000.0)  # -1: not measured
    assert label == T_AFTER_TRIGGER and np.allclose(t, [0.0, 0.1, 0.2])
    t, label = time_after_contact_ms(np.arange(3), 1, 0.0)  # no frame rate: frame offsets
    assert label == "frames after contact" and np.allclose(t, [-1, 0, 1])


def test_volume_text_prefixes_and_significant_std():
    assert volume_text(0.0161, 0.00002) == "16.10 nL (std 0.020 nL)"
    assert volume_text(0.0161, 0.0) == "16.10 nL (std 0.0 nL)"
    assert volume_text(4.19, 0.05) == "4.190 uL (std 0.050 uL)"
    assert volume_text(12.5) == "12.50 uL"
    assert volume_text(float("nan"), 0.1) == "n/a"


def _image_session(tmp_path, contact=CONTACT, volume_mm3=0.0161, meshes=False):
    """An image-folder recording (no trigger: the stored t_s are frame / fps, as the pipeline
    writes them for a folder) with one run of N frames, frame 0 flagged, and a measurement whose
    contact frame is `contact` (None: not measured)."""
    folder = tmp_path / "imgs"
    folder.mkdir()
    for k in range(N):
        cv2.imwrite(str(folder / f"drop_{k:04d}.png"), np.full((96, 128), 3000 + k, np.uint16))
    images.write_sidecar(folder, fps=FPS)
    s = Session.create(tmp_path / "s.h5")
    rid, _ = s.add_recording(folder, {"substrate": "SiOx", "alpha_deg": 0.0})
    if contact is not None:
        s.write_group(f"measurements/{rid}", {"beta": np.array([[k, 1.0 + 0.1 * k] for k in range(contact, N)])},
                      {"V_GT_mm3": volume_mm3, "V_GT_std_mm3": volume_mm3 * 0.01, "contact_frame": contact})
    where = f"reconstruction/{rid}/{RUN}"
    if meshes:
        import trimesh

        from labkit.recon.infer import contours
        (tmp_path / "meshes").mkdir()
    for k in range(N):
        row = {"frame": k, "t_s": k / FPS, "ok": k != 0, "reason": "" if k else "no drop in the view",
               "volume_mm3": volume_mm3 * (1 + 0.01 * k) if k else np.nan, "iou": np.nan, "seconds": 0.1}
        extra, mesh = None, None
        if meshes and k:
            m = trimesh.creation.icosphere(2, radius=1.0)
            m.apply_scale([1.0 + 0.1 * k, 1.0 + 0.1 * k, 1.0 / (1.0 + 0.2 * k)])
            m.apply_translation([0, 0, -m.bounds[0][2]])
            mesh = tmp_path / "meshes" / f"frame_{k:05d}.ply"
            m.export(mesh)
            extra = contours(m)
        s.store_frame(where, row, extra, mesh=mesh,
                      run_attrs={"variant": "C", "geometry": GEOM, "frames_requested": [0, N],
                                 "V_GT_mm3": volume_mm3})
    write_summary(s, where)
    return s, rid


def _arr(v):
    """A plotly trace array: a list, or a base64 typed array {"dtype", "bdata"}."""
    if isinstance(v, dict) and "bdata" in v:
        return np.frombuffer(base64.b64decode(v["bdata"]), np.dtype(v["dtype"]))
    return np.asarray(v, float)


def _figures(text):
    """(traces, layout) of every Plotly.newPlot call in the page, read as JSON."""
    dec, out = json.JSONDecoder(), []
    for m in re.finditer(r'Plotly\.newPlot\(\s*"[^"]+",\s*', text):
        data, end = dec.raw_decode(text, m.end())
        rest = text[end:].lstrip()
        assert rest.startswith(",")
        layout, _ = dec.raw_decode(rest[1:].lstrip())
        out.append((data, layout))
    return out


def _expected_t(frames):
    return (np.asarray(frames, float) - CONTACT) / FPS * 1e3


def test_image_folder_contact_frame_is_t0_in_png_data(tmp_path):
    s, rid = _image_session(tmp_path, meshes=True)
    d = volume_data(s, rid, RUN)
    assert d["label"] == T_AFTER_CONTACT and d["contact_t"] == 0.0
    assert np.allclose(d["t"], _expected_t(range(N)))
    assert d["t"][CONTACT] == 0.0 and (d["t"][:CONTACT] < 0).all()  # falling frames at negative t
    assert d["unit"] == "nL" and math.isclose(d["V_GT"], 16.1) and math.isclose(d["V_GT_std"], 0.161)
    assert np.allclose(d["volume"][1:], [16.1 * (1 + 0.01 * k) for k in range(1, N)])  # V(t), not a ratio
    assert list(d["frame"][~d["ok"]]) == [0] and d["reason"][0] == "no drop in the view"
    for plot in (volume_plot, contour_plot):
        p = plot(s, rid, RUN, tmp_path / f"{plot.__name__}.png")
        assert cv2.imread(str(p)) is not None


def test_image_folder_contact_frame_is_t0_in_the_page(tmp_path):
    pytest.importorskip("plotly", reason="plotly is not installed (pip install labkit[report])")
    from labkit.campaign.html import write_html

    s, rid = _image_session(tmp_path, meshes=True)
    text = write_html([s], tmp_path / "r.html").read_text()
    figs = _figures(text)
    vol = next((data, lay) for data, lay in figs if any(t.get("name") == "reconstructed V_R" for t in data))
    trace = next(t for t in vol[0] if t.get("name") == "reconstructed V_R")
    assert np.allclose(_arr(trace["x"]), _expected_t(range(1, N)))  # the ok frames 1..5; contact at 0
    assert np.allclose(_arr(trace["y"]), [16.1 * (1 + 0.01 * k) for k in range(1, N)])
    assert vol[1]["xaxis"]["title"]["text"] == T_AFTER_CONTACT
    assert vol[1]["yaxis"]["title"]["text"] == "volume (nL)"
    assert any(sh.get("x0") == 0.0 for sh in vol[1].get("shapes", []))  # the contact line at t = 0
    beta = next(data for data, _ in figs if any(t.get("name") == "beta = D / D0" for t in data))
    assert np.allclose(_arr(beta[0]["x"]), _expected_t(range(CONTACT, N)))
    assert {t.get("legend", "legend") for t in beta} == {"legend"}  # beta alone in the first legend
    surf = next(lay for _, lay in figs if lay.get("sliders"))
    slider = surf["sliders"][0]
    assert slider["currentvalue"]["prefix"] == "t after contact: "
    assert [st["label"] for st in slider["steps"]] == [f"{t:.3f} ms" for t in _expected_t(range(1, N))]
    markup = re.sub(r"<script[^>]*>.*?</script>", "", text, flags=re.S)
    assert "t after contact = 0.000 ms" in markup and "t after contact = -0.167 ms" in markup  # strip captions
    assert "V_GT 16.10 nL (std 0.16 nL)" in markup
    assert "t after trigger" not in text and '"t (ms)"' not in text  # one label on the whole page


def test_no_contact_frame_is_after_trigger_and_says_so(tmp_path):
    pytest.importorskip("plotly", reason="plotly is not installed (pip install labkit[report])")
    from labkit.campaign.html import write_html

    s, rid = _image_session(tmp_path, contact=None, volume_mm3=4.19)
    d = volume_data(s, rid, RUN)
    assert d["label"] == T_AFTER_TRIGGER and d["contact_t"] is None and d["unit"] == "uL"
    assert np.allclose(d["t"], np.arange(N) / FPS * 1e3)
    assert cv2.imread(str(volume_plot(s, rid, RUN, tmp_path / "v.png"))) is not None
    text = write_html([s], tmp_path / "r.html").read_text()
    vol = next(lay for data, lay in _figures(text) if any(t.get("name") == "reconstructed V_R" for t in data))
    assert vol["xaxis"]["title"]["text"] == T_AFTER_TRIGGER and NO_CONTACT_NOTE in vol["title"]["text"]
    assert T_AFTER_CONTACT not in text
