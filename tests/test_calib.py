"""Calibration and drop measurement on simulated exports with known truth."""

import cv2
import numpy as np
import pytest

from labkit.calib.crosstalk import estimate_crosstalk
from labkit.calib.drop import dimensionless, drop_contour, fit_ellipse, measure_sequence
from labkit.calib.substrate import fit_mirror_line, fit_substrate_line
from labkit.errors import CalibrationError
from labkit.io import photron
from labkit.recon.preprocess import shadow_mask, unmix
from labkit.synth import shapes
from labkit.synth.camera import CameraSettings, record_impact
from labkit.synth.impact import sequence_for
from labkit.synth.optics import Camera, RigOptics, Sensor
from labkit.synth.render import render


@pytest.fixture(scope="module")
def flat_export(tmp_path_factory):
    d = tmp_path_factory.mktemp("cam")
    seq = sequence_for("flat", U0_m_s=0.7)
    st = CameraSettings(width=192, height=160, mm_per_px=0.03, substrate_row=140.0, frames=62,
                        pre_trigger_frames=50)
    hp = record_impact(d / "drop", seq, st, seed=3)
    return hp, seq, st


def _blue(rec):
    lights, _ = unmix(rec[:].astype(np.float64), Sensor().crosstalk, dark=Sensor().dark_counts)
    return lights[..., 2]


def test_substrate_line_within_a_third_of_a_pixel(flat_export):
    hp, _, st = flat_export
    blue = _blue(photron.open(hp))
    line = fit_substrate_line(blue[0])
    # z = 0 lies at row coordinate substrate_row in pixel-edge terms, i.e. substrate_row - 0.5 in centres
    assert abs(line.row_at(96) - (st.substrate_row - 0.5)) < 0.3
    assert line.confidence > 0.9 and abs(line.tilt_deg) < 0.1


def test_tilted_line_and_refusal():
    H, W = 120, 200
    rows = np.arange(H)[:, None]
    cols = np.arange(W)[None, :]
    edge = 80.3 + 0.05 * cols
    img = np.clip(edge - rows + 0.5, 0, 1) * 1000.0 + 40.0  # bright above the line, dark below
    line = fit_substrate_line(img)
    assert line.slope == pytest.approx(0.05, abs=2e-3)
    assert abs(line.row_at(100) - (80.3 + 5.0)) < 0.3
    with pytest.raises(CalibrationError, match="no substrate band"):
        fit_substrate_line(np.full((50, 60), 1000.0))
    noisy = img.copy()
    noisy[:, ::2] = np.roll(img, 9, axis=0)[:, ::2]  # every other column disagrees by 9 rows
    with pytest.raises(CalibrationError, match="not trusted"):
        fit_substrate_line(noisy)


def test_mirror_line():
    img = np.full((200, 100), 1000.0)
    cv2.circle(img, (50, 60), 20, 0, -1)
    cv2.circle(img, (50, 160), 20, 0, -1)  # mirror image about row 110
    line = fit_mirror_line(img)
    assert abs(line.row_at(50) - 109.5) < 1.0


def test_ellipse_fit_matches_opencv_ams():
    # a dark ellipse (semi-axes 40 x 30 px at 100.3, 90.7), pixel coverage from 8x8 supersampling
    ss = 8
    yy, xx = np.mgrid[0:200 * ss, 0:200 * ss]
    inside = (((xx + 0.5) / ss - 0.5 - 100.3) / 40.0) ** 2 + (((yy + 0.5) / ss - 0.5 - 90.7) / 30.0) ** 2 <= 1
    img = 1000.0 * (1 - inside.reshape(200, ss, 200, ss).mean((1, 3)))
    c = drop_contour(img, 1000.0)
    e = fit_ellipse(c)
    (cx, cy), (w, h), _ = cv2.fitEllipseAMS(c.astype(np.float32))
    assert e.col == pytest.approx(cx) and e.row == pytest.approx(cy)
    assert {round(2 * e.a, 3), round(2 * e.b, 3)} == {round(w, 3), round(h, 3)}
    assert e.a == pytest.approx(40.0, abs=0.1) and e.b == pytest.approx(30.0, abs=0.1)
    assert e.col == pytest.approx(100.3, abs=0.05) and e.row == pytest.approx(90.7, abs=0.05)


def test_reference_volume_and_velocity(flat_export):
    hp, seq, st = flat_export
    rec = photron.open(hp)
    blue = _blue(rec)
    line = fit_substrate_line(blue[0])
    m = measure_sequence(blue, line.row_at(96), st.mm_per_px, rec.header.fps)
    assert m.V_GT_mm3 == pytest.approx(seq.volume_mm3, rel=0.005)
    assert m.U0_m_s == pytest.approx(seq.U0_m_s, rel=0.01)
    assert m.contact_frame == st.pre_trigger_frames  # trigger frame 0 is contact
    assert m.V_GT_std_mm3 / m.V_GT_mm3 < 0.01
    d = dimensionless(m.D0_mm, m.U0_m_s)
    assert d["We"] == pytest.approx(m.We) and 10 < m.We < 20


def test_no_drop_is_refused():
    frames = np.full((5, 60, 80), 1000.0)
    frames[:, 50:] = 30.0
    with pytest.raises(CalibrationError, match="never reaches"):
        measure_sequence(frames, 49.5, 0.02, 7500)


def test_crosstalk_recovered_within_one_percent():
    cam = Camera.square(96)
    T = np.array([[1.0, 0.11, 0.03], [0.09, 1.0, 0.13], [0.02, 0.08, 1.0]])
    sensor = Sensor(crosstalk=T, full_scale=3000.0)
    single = {}
    drop = shapes.Sphere(1.0, (0, 0, 1.5))
    for k, name in enumerate(("red", "green", "blue")):
        opt = RigOptics.paper(camera=cam, sensor=sensor, substrate=False)
        r = render(drop, opt, noise=False)
        rad = np.zeros_like(r.radiance)
        if k < 2:
            rad[..., k] = r.radiance[..., k]
            # a broad, unclipped patch of that LED's light (a white card in the beam)
            rad[20:60, 20:60, k] = np.linspace(0.2, 0.8, 40)[None, :]
        else:
            rad[..., 2] = r.radiance[..., 2]
        from labkit.synth.render import sensor_counts

        single[name] = sensor_counts(rad, RigOptics(sensor=sensor), noise=True, seed=k)
    ct = estimate_crosstalk(single, dark=sensor.dark_counts)
    # within 1 % of the main response in every entry
    assert np.abs(ct.matrix - T).max() < 0.01
    assert 1.0 < ct.condition < 2.0
    with pytest.raises(CalibrationError, match="missing: blue"):
        estimate_crosstalk({"red": single["red"], "green": single["green"]})


def test_shadow_mask_fills_glare_and_removes_substrate():
    img = np.full((100, 100), 1000.0)
    cv2.circle(img, (50, 50), 20, 0, -1)
    img[45:55, 45:55] = 1000.0  # a bright p=1 point inside
    img[80:] = 0.0  # substrate band
    m = shadow_mask(img, 1000.0, substrate_row=80.0)
    assert m[50, 50] and not m[85].any() and m.sum() == pytest.approx(np.pi * 20 ** 2, rel=0.05)


def test_scale_from_cannula():
    from labkit.calib.scale import scale_from_cannula

    ss = 8
    W = 120
    x = (np.arange(W * ss) + 0.5) / ss - 0.5
    bar = ((x > 50.3) & (x < 50.3 + 15.5)).reshape(W, ss).mean(1)  # 15.5 px wide cannula
    img = np.tile(1000.0 * (1 - bar), (40, 1))
    s = scale_from_cannula(img, 0.31, rows=slice(0, 20))
    assert s["width_px"] == pytest.approx(15.5, abs=0.05)
    assert s["mm_per_px"] == pytest.approx(0.31 / 15.5, rel=0.005)
    with pytest.raises(CalibrationError, match="no cannula"):
        scale_from_cannula(np.full((40, 120), 1000.0), 0.31)


def test_contact_time_of_a_rebounding_drop():
    H, W, line = 120, 100, 100.0
    frames = []
    heights = [60, 50, 40, 30, 20, 12, 8, 0, 0, 0, 5, 12]  # gap (px) between drop bottom and the line
    for gap in heights:
        img = np.full((H, W), 1000.0)
        img[100:] = 20.0
        cv2.circle(img, (50, int(line - 1 - 12 - gap)), 12, 20.0, -1)
        frames.append(img)
    m = measure_sequence(frames, line - 0.5, 0.05, 1000.0, pre_frames=5)
    assert m.contact_frame == 7 and m.liftoff_frame == 10
    assert m.contact_time_s == pytest.approx(3 / 1000.0)


def test_grooved_substrate_line_is_the_ridge_tops(tmp_path):
    """Seen along its grooves (alpha = 0), PLA's edge is a square wave: fit the ridges, report the depth."""
    st = CameraSettings(width=192, height=160, mm_per_px=0.02, substrate_row=140.0, frames=2, pre_trigger_frames=2)
    seq = sequence_for("PLA", alpha_deg=0.0)
    hp = record_impact(tmp_path / "pla", seq, st)
    line = fit_substrate_line(_blue(photron.open(hp))[0])
    assert line.kind == "grooved"
    assert abs(line.row_at(96) - (st.substrate_row - 0.5)) < 0.3
    assert line.groove_depth_px == pytest.approx(seq.substrate.groove_depth_mm / st.mm_per_px, abs=0.5)
