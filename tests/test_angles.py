"""Contact angles (labkit.calib.angles, `labkit angles`) on drops drawn here with plain numpy.

The drops are drawn independently of labkit's renderer: a spherical cap, or an axisymmetric
Young-Laplace profile integrated here with scipy's solve_ivp, on a 5x5 supersampled grid, with a
dark band (or a mirror reflection, or a grey edge) below a tilted baseline, Gaussian blur, noise
and 8-bit quantisation.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp
from scipy.ndimage import gaussian_filter

from labkit.calib import angles
from labkit.errors import CalibrationError

BG, DROP = 220.0, 30.0


def yl_half_width(theta_deg: float, bond: float):
    """(depth z below the apex, half-width x) of a sessile Young-Laplace profile down to angle theta,
    in units of the apex radius, and the profile's total depth. Arc-length ODE from the apex."""
    def f(s, y):
        x, z, phi = y
        return [np.cos(phi), np.sin(phi), 2.0 + bond * z - (np.sin(phi) / x if x > 0 else 1.0)]

    def reach(s, y):
        return y[2] - math.radians(theta_deg)
    reach.terminal = True
    sol = solve_ivp(f, (1e-6, 20.0), [1e-6, 0.0, 1e-6], events=reach, max_step=0.01, rtol=1e-10, atol=1e-12)
    x, z = sol.y[0], sol.y[1]
    return z, x, float(z[-1])


def draw(theta_deg: float, bond: float = 0.0, radius_px: float = 70.0, size=(200, 300), tilt_deg: float = 0.0,
         substrate: str = "dark", blur: float = 1.0, noise: float = 2.0, seed: int = 0, base_row: float = 140.0):
    """An 8-bit image of a sessile drop of contact angle theta (deg) whose widest half-extent is
    `radius_px`, standing on a baseline through (W/2, base_row) tilted by tilt_deg (deg)."""
    H, W = size
    ss = 5
    off = (np.arange(ss) + 0.5) / ss - 0.5
    rr = (np.arange(H)[:, None] + off[None, :]).ravel()
    cc = (np.arange(W)[:, None] + off[None, :]).ravel()
    R, C = np.meshgrid(rr, cc, indexing="ij")
    t = math.radians(tilt_deg)
    dc, dr = C - W / 2, R - base_row
    u = dc * math.cos(t) + dr * math.sin(t)      # along the baseline
    h = dc * math.sin(t) - dr * math.cos(t)      # height above it
    if bond == 0.0:
        th = math.radians(theta_deg)
        Rc = radius_px / (math.sin(th) if theta_deg <= 90 else 1.0)
        hc = -Rc * math.cos(th)
        inside = lambda uu, hh: (uu ** 2 + (hh - hc) ** 2 < Rc ** 2) & (hh > 0)  # noqa: E731
    else:
        z, x, depth = yl_half_width(theta_deg, bond)
        b = radius_px / x.max()
        zz, xx = z * b, x * b
        inside = lambda uu, hh: (hh > 0) & (np.abs(uu) < np.interp(depth * b - hh, zz, xx, right=-1.0))  # noqa: E731
    drop = inside(u, h)
    img = np.where(drop, DROP, BG)
    if substrate == "dark":
        img = np.where(h <= 0, DROP, img)
    elif substrate == "grey":
        img = np.where(h <= 0, 140.0, img)
    elif substrate == "mirror":
        img = np.where((h <= 0) & inside(u, -h), 50.0, img)
    img = img.reshape(H, ss, W, ss).mean(axis=(1, 3))
    if blur:
        img = gaussian_filter(img, blur)
    rng = np.random.default_rng(seed)
    img = img + rng.normal(0, noise, img.shape)
    return np.clip(np.round(img), 0, 255).astype(np.uint8)


def measured(img, methods="all", **kw):
    line = angles.find_baseline([img])
    return angles.measure_angles(img, line, methods=methods, **kw), line


def err(res, method, truth):
    """Largest |left - truth|, |right - truth| of one method (deg)."""
    r = res["methods"][method]
    return max(abs(r["left_deg"] - truth), abs(r["right_deg"] - truth))


CAP_ANGLES = (20, 40, 60, 90, 120, 140, 160)


def cap(theta, substrate, tilt, seed=0):
    """A cap whose drop (and reflection) fits the 200 x 300 frame: smaller above 90 deg."""
    mirror = substrate == "mirror"
    return draw(theta, radius_px=70 if theta < 120 else (45 if mirror else 55), tilt_deg=tilt, substrate=substrate,
                seed=seed, blur=1.2, base_row=100 if mirror else 150)


def tangent_tolerance(theta):
    """deg: a degree-2 polynomial extrapolated over the left-out 3 px loses accuracy as the profile
    near the contact point turns flat (at 160 deg, 3 px of height are 9 px of profile)."""
    return 2.5 if theta >= 160 else 2.0


@pytest.mark.parametrize("theta", CAP_ANGLES)
def test_spherical_caps_on_a_tilted_dark_band(theta):
    res, line = measured(cap(theta, "dark", 2.0))
    assert line.kind == "dark" and abs(line.tilt_deg - 2.0) < 0.05
    for m in ("circle", "ellipse", "young-laplace"):
        assert err(res, m, theta) < 1.0, (m, res["methods"][m])
    assert err(res, "tangent", theta) < tangent_tolerance(theta), res["methods"]["tangent"]


@pytest.mark.parametrize("theta", (20, 60, 120, 160))
def test_spherical_caps_on_a_mirror(theta):
    res, line = measured(cap(theta, "mirror", 3.0, seed=1))
    assert line.kind == "mirror" and abs(line.tilt_deg - 3.0) < 0.1
    for m in ("circle", "ellipse", "young-laplace"):
        assert err(res, m, theta) < 1.0, (m, res["methods"][m])
    assert err(res, "tangent", theta) < tangent_tolerance(theta), res["methods"]["tangent"]


def test_a_hemisphere_on_a_mirror_is_90_deg_whatever_the_tilt_found():
    # a hemisphere and its reflection make a full circle: symmetric about any line through its
    # centre, so the tilt is not determined, but every fit still crosses the line at 90 deg
    res, line = measured(cap(90, "mirror", 0.0, seed=2))
    assert line.kind == "mirror"
    for m in ("circle", "ellipse", "young-laplace"):
        assert err(res, m, 90) < 1.0, (m, res["methods"][m])


@pytest.mark.parametrize("theta", (40, 140))
def test_a_grey_edge_substrate(theta):
    res, line = measured(cap(theta, "grey", 1.0, seed=3))
    assert line.kind == "grey" and abs(line.tilt_deg - 1.0) < 0.05
    assert err(res, "circle", theta) < 1.0 and err(res, "young-laplace", theta) < 1.0
    assert err(res, "tangent", theta) < 2.0


@pytest.mark.parametrize("theta,bond", [(30, 1.0), (90, 0.3), (90, 1.0), (150, 1.0)])
def test_young_laplace_profiles_up_to_bond_1(theta, bond):
    img = draw(theta, bond=bond, radius_px=70 if theta < 120 else 55, tilt_deg=1.5, substrate="dark", seed=4,
               blur=1.2)
    res, _ = measured(img, methods=["young-laplace", "circle"])
    yl = res["methods"]["young-laplace"]
    assert err(res, "young-laplace", theta) < 1.0, yl
    assert abs(yl["bond"] - bond) < 0.25 * bond + 0.05
    if theta >= 90 and bond == 1.0:  # the drawn drop is not a cap: the circle's assumption fails
        assert err(res, "circle", theta) > 5.0


def test_a_flattened_drop_on_a_mirror_gets_a_level_mirror_line_not_its_own_axis():
    # drop and reflection are also symmetric about the drop's vertical axis
    img = draw(90, bond=1.0, radius_px=60, tilt_deg=2.0, substrate="mirror", seed=7, blur=1.2, base_row=100)
    res, line = measured(img, methods="young-laplace")
    assert line.kind == "mirror" and abs(line.tilt_deg - 2.0) < 0.2
    assert err(res, "young-laplace", 90) < 1.0


def test_a_glare_point_inside_the_drop_is_ignored():
    img = cap(100, "dark", 1.0, seed=8).astype(float)
    rr, cc = np.ogrid[:200, :300]
    img[(rr - 110) ** 2 + (cc - 150) ** 2 < 10 ** 2] = 250.0  # a backlight glare point in the drop
    res, _ = measured(img.astype(np.uint8))
    for m in ("circle", "young-laplace"):
        assert err(res, m, 100) < 1.0, (m, res["methods"][m])


def test_the_left_out_zone_follows_the_measured_blur():
    line = angles.find_baseline([draw(60, blur=0.6)])
    sharp = angles.drop_profile(draw(60, blur=0.6), line)
    soft = angles.drop_profile(draw(60, blur=2.0), line)
    assert 0.6 < sharp.blur_px < 1.1 and 1.8 < soft.blur_px < 2.4
    assert soft.exclude_px == pytest.approx(angles.EXCLUDE_BLURS * soft.blur_px)
    assert angles.drop_profile(draw(60, blur=0.6), line, exclude_px=4.0).exclude_px == 4.0


def test_the_tangent_angle_hardly_moves_with_the_window():
    # the private 6 px line fit this replaces moved by tens of degrees with its window
    img = cap(60, "dark", 2.0, seed=5)
    line = angles.find_baseline([img])
    got = [angles.measure_angles(img, line, "tangent", window_radii=w)["methods"]["tangent"]
           for w in (0.25, 0.35, 0.5)]
    vals = [g[s] for g in got for s in ("left_deg", "right_deg")]
    assert max(vals) - min(vals) < 2.0 and all(abs(v - 60) < 2.0 for v in vals)
    px = angles.measure_angles(img, line, "tangent", window_px=20.0)["methods"]["tangent"]
    assert px["window_px"] == [20.0, 20.0] and abs(px["window_radii"][0] - 20.0 / 70) < 0.02


def test_no_drop_on_the_baseline_is_a_calibration_error():
    img = draw(60, substrate="dark")
    img[:140] = BG  # the drop wiped out above the band
    line = angles.find_baseline([draw(60, substrate="dark")])
    with pytest.raises(CalibrationError, match="no drop"):
        angles.measure_angles(img, line)
    with pytest.raises(CalibrationError, match="method"):
        angles.measure_angles(img, line, methods="spline")


def _cli(args, capsys):
    from labkit.cli import main

    try:
        main(args)
        code = 0
    except SystemExit as exc:
        code = exc.code
    out = capsys.readouterr()
    return code, out.out, out.err


def test_cli_on_a_single_image_prints_json_and_a_table(tmp_path, capsys):
    import cv2

    p = tmp_path / "sessile.png"
    cv2.imwrite(str(p), cap(120, "dark", 2.0, seed=6))
    code, out, _ = _cli(["angles", str(p), "--json", "--method", "circle", "--method", "tangent"], capsys)
    assert code == 0
    d = json.loads(out)
    assert d["format"] == "image" and d["methods"] == ["circle", "tangent"]
    assert d["baseline"]["kind"] == "dark" and abs(d["baseline"]["tilt_deg"] - 2.0) < 0.05
    fr = d["frames"][0]
    assert abs(fr["methods"]["circle"]["left_deg"] - 120) < 1.0
    assert abs(fr["methods"]["tangent"]["right_deg"] - 120) < 2.0
    assert set(d["assumptions"]) == {"circle", "tangent"}
    code, out, _ = _cli(["angles", str(p), "--method", "ellipse"], capsys)
    assert code == 0 and "ellipse" in out and "dark" in out


def test_cli_on_an_image_folder_measures_each_frame(tmp_path, capsys):
    import cv2

    d = tmp_path / "run"
    d.mkdir()
    for i, th in enumerate((50, 60, 70)):
        cv2.imwrite(str(d / f"img{i:03d}.png"), draw(th, tilt_deg=1.0, seed=i))
    code, out, _ = _cli(["angles", str(d), "--json", "--method", "circle", "--fps", "100"], capsys)
    assert code == 0
    res = json.loads(out)
    got = [f["methods"]["circle"]["left_deg"] for f in res["frames"]]
    assert np.allclose(got, [50, 60, 70], atol=1.0)
    assert [f["time_s"] for f in res["frames"]] == [0.0, 0.01, 0.02]
    code, out, _ = _cli(["angles", str(d), "--json", "--method", "circle", "--frames", "1:"], capsys)
    assert code == 0 and [f["frame"] for f in json.loads(out)["frames"]] == [1, 2]


def test_cli_on_a_tiff_stack_without_a_frame_rate(tmp_path, capsys):
    import tifffile

    p = tmp_path / "stack.tif"
    tifffile.imwrite(p, np.stack([draw(th, seed=i) for i, th in enumerate((40, 80))]), photometric="minisblack")
    code, out, _ = _cli(["angles", str(p), "--json", "--method", "circle"], capsys)
    assert code == 0
    res = json.loads(out)
    assert res["format"] == "tiff-stack" and res["settings"]["fps"] is None
    assert np.allclose([f["methods"]["circle"]["right_deg"] for f in res["frames"]], [40, 80], atol=1.0)
    assert all("time_s" not in f for f in res["frames"])


def test_a_small_drop_in_a_large_frame():
    # the drop covers about 0.15 % of the frame: its dark level is still found
    img = draw(60, radius_px=22, size=(400, 560), base_row=330, blur=0.8)
    res, _ = measured(img, methods=["circle", "young-laplace"])
    assert err(res, "circle", 60) < 1.0 and err(res, "young-laplace", 60) < 1.0


def test_cli_errors_are_one_line(tmp_path, capsys):
    import cv2

    p = tmp_path / "blank.png"
    cv2.imwrite(str(p), np.full((120, 160), 200, np.uint8))
    code, out, errs = _cli(["angles", str(p)], capsys)
    assert code == 1 and errs.startswith("error:") and len(errs.strip().splitlines()) <= 2
    code, _, errs = _cli(["angles", str(p), "--window", "0.3", "--window-px", "10"], capsys)
    assert code == 1 and "not both" in errs
