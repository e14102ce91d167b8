"""Surface quantities of a reconstructed frame and of a recording (labkit.analysis.surface), checked on
shapes whose answers are known in closed form, built here from numpy (not by labkit's renderer or
impact model), and once against the impact model's own footprint."""

import json
import math

import h5py
import numpy as np
import pytest
import trimesh

from labkit.analysis.surface import (ANGLE_BINS, CONTACT_CELLS, FOOTPRINT_CELLS, FRAME_QUANTITIES, QUANTITIES,
                                     RECORDING_QUANTITIES, contact_line_speed, frame_surface, recording_surface)
from labkit.errors import LabkitError

H = 0.02  # the grid cell the shapes are measured with, mm (a 128 grid over a 2.56 mm view)


def revolved(profile, n_phi=256, sx=1.0, sy=1.0, yaw_deg=0.0, center=(0.0, 0.0, 0.0)) -> trimesh.Trimesh:
    """Closed surface of revolution of a (m, 2) (rho, z) profile that starts and ends on the axis,
    stretched by sx, sy along its own x, y, turned by yaw_deg about z, moved to `center` (mm)."""
    phi = np.linspace(0, 2 * np.pi, n_phi, endpoint=False)
    verts, starts, on_axis = [], [], []
    for rho, z in profile:
        starts.append(len(verts))
        on_axis.append(rho == 0)
        if rho == 0:
            verts.append((0.0, 0.0, z))
        else:
            verts += [(sx * rho * math.cos(p), sy * rho * math.sin(p), z) for p in phi]
    k = np.arange(n_phi)
    k1 = (k + 1) % n_phi
    faces = []
    for i in range(len(profile) - 1):
        a, b = starts[i], starts[i + 1]
        if on_axis[i]:
            faces.append(np.stack([np.full(n_phi, a), b + k1, b + k], 1))
        elif on_axis[i + 1]:
            faces.append(np.stack([a + k, a + k1, np.full(n_phi, b)], 1))
        else:
            faces += [np.stack([a + k, a + k1, b + k1], 1), np.stack([a + k, b + k1, b + k], 1)]
    c, s = math.cos(math.radians(yaw_deg)), math.sin(math.radians(yaw_deg))
    v = np.array(verts) @ np.array([[c, s, 0], [-s, c, 0], [0, 0, 1]]) + np.asarray(center, float)
    m = trimesh.Trimesh(v, np.concatenate(faces), process=False)
    if m.volume < 0:
        m.invert()
    return m


def cap(R, theta_deg, step=H / 2, **kw) -> trimesh.Trimesh:
    """Spherical cap of radius R (mm) on z = 0 with contact angle theta: the profile from the centre
    of the wetted disc out to the contact line and up over the sphere to the apex, `step` mm apart."""
    th = math.radians(theta_deg)
    rc = R * math.sin(th)
    disc = np.linspace(0.0, rc, max(2, math.ceil(rc / step)) + 1)
    psi = np.linspace(th, 0.0, max(2, math.ceil(R * th / step)) + 1)  # polar angle from the top
    prof = np.concatenate([np.stack([disc, np.zeros_like(disc)], 1),
                           np.stack([R * np.sin(psi), -R * math.cos(th) + R * np.cos(psi)], 1)[1:]])
    prof[-1, 0] = 0.0
    return revolved(prof, **kw)


def sphere(R, z_centre, x=0.0, step=H / 2) -> trimesh.Trimesh:
    psi = np.linspace(math.pi, 0.0, math.ceil(R * math.pi / step) + 1)
    prof = np.stack([R * np.sin(psi), R * np.cos(psi)], 1)
    prof[0, 0] = prof[-1, 0] = 0.0
    return revolved(prof, center=(x, 0.0, z_centre))


# --------------------------------------------------------------------------- one frame


@pytest.mark.parametrize("theta", [30.0, 60.0, 90.0, 120.0, 150.0])
def test_spherical_cap_footprint_apex_and_contact_angle(theta):
    R, D0 = 1.0, 2.1
    s = frame_surface(cap(R, theta), D0, voxel_mm=H)
    v = s.values
    th = math.radians(theta)
    rc = R * math.sin(th)
    # the footprint is the section FOOTPRINT_CELLS h above the base: its radius differs from the contact
    # line's by that height times |cot theta| (module docstring); 0.05 h for the polygon and the bins
    tol_r = FOOTPRINT_CELLS * H * abs(1 / math.tan(th)) + 0.05 * H
    assert abs(v["footprint_radius_mm"] - rc) <= tol_r
    assert abs(v["footprint_x_mm"] - 2 * rc) <= 2 * tol_r and abs(v["footprint_y_mm"] - 2 * rc) <= 2 * tol_r
    assert v["beta_A"] == pytest.approx(2 * v["footprint_radius_mm"] / D0)
    assert abs(v["beta_A"] - 2 * rc / D0) <= 2 * tol_r / D0
    assert v["apex_height_mm"] == pytest.approx(R * (1 - math.cos(th)), abs=1e-9)
    # the angle everywhere on the line; tolerance: half the turn of the surface over one cell there
    tol_th = math.degrees(0.5 * H / rc)
    assert np.isfinite(s.theta_deg).all() and len(s.theta_deg) == ANGLE_BINS
    assert np.abs(s.theta_deg - theta).max() <= tol_th
    assert abs(v["theta_mean_deg"] - theta) <= tol_th
    assert v["theta_min_deg"] >= theta - tol_th and v["theta_max_deg"] <= theta + tol_th
    assert not v["detached"] and v["components"] == 1 and v["airborne"] == 0
    assert np.isnan(v["footprint_along_mm"])  # no groove azimuth given


def test_reading_the_angle_one_cell_up_would_fail_the_tolerance():
    """The fit to the contact line matters: the faces' mean angle (1.5 cells up) is off by more."""
    from labkit.analysis import surface

    theta, R = 30.0, 1.0
    m = cap(R, theta)
    tol_th = math.degrees(0.5 * H / (R * math.sin(math.radians(theta))))
    band = surface.ANGLE_BAND_CELLS
    mean_height = 0.5 * (band[0] + band[1]) * H  # d theta / dz = -1 / (R sin theta) on the cap
    assert math.degrees(mean_height / (R * math.sin(math.radians(theta)))) > tol_th
    s = frame_surface(m, 2.0, voxel_mm=H)
    assert abs(s.values["theta_mean_deg"] - theta) <= tol_th


def test_inward_wound_mesh_gives_the_same_answer():
    m = cap(1.0, 60.0)
    a = frame_surface(m, 2.0, voxel_mm=H).values
    inv = trimesh.Trimesh(m.vertices, m.faces[:, ::-1], process=False)
    b = frame_surface(inv, 2.0, voxel_mm=H).values
    assert b["footprint_area_mm2"] == pytest.approx(a["footprint_area_mm2"])
    assert b["theta_mean_deg"] == pytest.approx(a["theta_mean_deg"])


def _stretched_angle(theta_deg, sx, sy, phi_deg):
    """Contact angle of a spherical cap stretched by sx, sy at azimuth phi (deg, about its centre):
    the slope scales with |(cos psi / sx, sin psi / sy)|, psi the cap's own azimuth there."""
    phi = np.radians(phi_deg)
    psi = np.arctan2(np.sin(phi) / sy, np.cos(phi) / sx)
    g = math.tan(math.radians(theta_deg)) * np.hypot(np.cos(psi) / sx, np.sin(psi) / sy)
    return np.degrees(np.arctan(g))


@pytest.mark.parametrize("alpha", [90.0, 30.0])
def test_elliptical_cap_spreads_more_along_its_long_axis(alpha):
    """A cap stretched 1.25 x along the grooves, 0.8 x across, the grooves at alpha from the camera axis."""
    R, theta, sx, sy, D0 = 1.0, 60.0, 1.25, 0.8, 2.0
    rc = R * math.sin(math.radians(theta))
    m = cap(R, theta, sx=sx, sy=sy, yaw_deg=90.0 - alpha)  # body x turned onto the groove direction
    s = frame_surface(m, D0, voxel_mm=H, alpha_deg=alpha)
    v = s.values
    tol = 2 * (FOOTPRINT_CELLS * H * sx / math.tan(math.radians(theta)) + 0.05 * H)
    assert abs(v["footprint_along_mm"] - 2 * rc * sx) <= tol
    assert abs(v["footprint_across_mm"] - 2 * rc * sy) <= tol
    assert abs(v["footprint_area_mm2"] - math.pi * rc ** 2 * sx * sy) <= math.pi * rc * (sx + sy) * tol / 2
    if alpha == 90.0:  # grooves along x
        assert abs(v["beta_x"] - 2 * rc * sx / D0) <= tol / D0 and abs(v["beta_y"] - 2 * rc * sy / D0) <= tol / D0
        assert v["beta_x"] / v["beta_y"] == pytest.approx(sx / sy, rel=0.02)
    else:  # extents of the turned ellipse along x and y
        a = math.radians(90.0 - alpha)
        ex = 2 * rc * math.hypot(sx * math.cos(a), sy * math.sin(a))
        ey = 2 * rc * math.hypot(sx * math.sin(a), sy * math.cos(a))
        assert abs(v["footprint_x_mm"] - ex) <= tol and abs(v["footprint_y_mm"] - ey) <= tol
    # angle per bin: within the stretched cap's range over the bin, plus the cap's tolerance
    tol_th = math.degrees(0.5 * H / (rc * sy))
    w = 360.0 / ANGLE_BINS
    yaw = 90.0 - alpha
    for phi, got in zip(s.azimuth_deg, s.theta_deg):
        ref = _stretched_angle(theta, sx, sy, np.linspace(phi - w / 2, phi + w / 2, 21) - yaw)
        assert ref.min() - tol_th <= got <= ref.max() + tol_th, (phi, got, ref.min(), ref.max())
    assert v["theta_min_deg"] < theta - 3 < theta + 3 < v["theta_max_deg"]


def test_a_sphere_above_the_substrate_is_detached():
    R = 0.8
    s = frame_surface(sphere(R, R + 0.5), 1.6, voxel_mm=H).values
    assert s["detached"] and s["components"] == 1 and s["airborne"] == 1
    assert s["footprint_area_mm2"] == 0.0 and s["beta_A"] == 0.0
    assert np.isnan(s["theta_mean_deg"])
    assert s["apex_height_mm"] == pytest.approx(2 * R + 0.5, abs=1e-9)


def test_contact_is_decided_at_the_documented_height():
    R = 0.8
    near = frame_surface(sphere(R, R + (CONTACT_CELLS - 0.5) * H), 1.6, voxel_mm=H).values
    far = frame_surface(sphere(R, R + (CONTACT_CELLS + 0.5) * H), 1.6, voxel_mm=H).values
    assert not near["detached"] and near["footprint_area_mm2"] > 0
    assert far["detached"]


def test_two_blobs_are_a_break_up_and_a_body_above_a_partial_rebound():
    a, b = cap(0.6, 90.0), cap(0.5, 90.0)
    b.apply_translation((2.0, 0.0, 0.0))
    s = frame_surface(trimesh.util.concatenate([a, b]), 1.5, voxel_mm=H).values
    assert s["components"] == 2 and s["airborne"] == 0 and not s["detached"]
    assert s["footprint_area_mm2"] == pytest.approx(math.pi * (0.6 ** 2 + 0.5 ** 2), rel=2e-3)
    assert s["footprint_x_mm"] == pytest.approx(2.0 + 0.5 + 0.6, abs=2 * H)
    up = frame_surface(trimesh.util.concatenate([a, sphere(0.2, 1.5)]), 1.5, voxel_mm=H).values
    assert up["components"] == 2 and up["airborne"] == 1 and not up["detached"]
    assert up["footprint_area_mm2"] == pytest.approx(math.pi * 0.6 ** 2, rel=2e-3)
    assert up["apex_height_mm"] == pytest.approx(1.7, abs=1e-9)


def test_bad_input_is_refused():
    with pytest.raises(LabkitError, match="no faces"):
        frame_surface(trimesh.Trimesh(), 2.0, voxel_mm=H)
    with pytest.raises(LabkitError, match="D0"):
        frame_surface(cap(1.0, 60.0), 0.0, voxel_mm=H)


def test_the_quantity_table_has_units_and_descriptions():
    assert set(QUANTITIES) == set(FRAME_QUANTITIES) | set(RECORDING_QUANTITIES)
    for name, (unit, desc) in QUANTITIES.items():
        assert isinstance(unit, str) and desc and "\n" not in desc, name
    s = frame_surface(cap(1.0, 60.0), 2.0, voxel_mm=H)
    assert list(s.row()) == list(FRAME_QUANTITIES)


# --------------------------------------------------------------------------- one recording


def _series(fps=20000.0, D0=2.0, r_max=1.6, r_eq=1.1, t_spread=1.0, n=120, first=-5):
    """Rows of a drop that spreads as r = r_max sqrt(1 - (1 - t/ts)^2) up to ts (ms), then relaxes
    exponentially (tau 0.5 ms) to r_eq; before contact (t < 0) it is detached."""
    t = (np.arange(n) + first) / fps * 1e3
    r = np.where(t < t_spread, r_max * np.sqrt(np.clip(1 - (1 - t / t_spread) ** 2, 0, None)),
                 r_eq + (r_max - r_eq) * np.exp(-(t - t_spread) / 0.5))
    r[t < 0] = 0.0
    A = math.pi * r ** 2
    rows = {"ok": np.ones(n, bool), "detached": t < 0, "airborne": (t < 0).astype(int),
            "components": np.ones(n, int), "footprint_area_mm2": A, "footprint_radius_mm": r,
            "beta_A": 2 * r / D0, "beta_x": 2 * r / D0, "beta_y": 1.8 * r / D0,
            "theta_mean_deg": np.where(t < t_spread, 110.0, 60.0)}
    return t, r, rows


def test_recording_quantities_of_a_known_series():
    t, r, rows = _series()
    fps = 20000.0
    out = recording_surface(t, rows, sigma_r_mm=H / 2)
    assert set(RECORDING_QUANTITIES) <= set(out)
    assert out["beta_max"] == pytest.approx(1.6, abs=1e-12)  # the series holds the peak frame (t = 1 ms)
    assert out["t_max_ms"] == pytest.approx(1.0)
    assert out["beta_y_max"] == pytest.approx(0.9 * 1.6)
    assert out["t_contact_ms"] == pytest.approx(1e3 / fps)  # t = 0 has r = 0: no footprint
    assert out["outcome"] == "deposition"
    # the fastest advance is at the first frames (r ~ sqrt(t)): the finite difference must match the
    # chord slope there within its stated uncertainty
    ser = out["series"]
    u, su, ts = np.array(ser["U_cl_mm_s"]), np.array(ser["sigma_U_cl_mm_s"]), np.array(ser["t_ms"])
    exact = np.where(ts < 1.0, 1.6 * (1 - ts) / np.sqrt(np.clip(1 - (1 - ts) ** 2, 1e-12, None)),
                     -(0.5 / 0.5) * np.exp(-(ts - 1.0) / 0.5)) * 1e3  # mm/ms -> mm/s
    smooth = (ts > 0.2) & (np.abs(ts - 1.0) > 0.1)  # away from the sqrt onset and the kink at ts
    assert np.all(np.abs(u[smooth] - exact[smooth]) <= su[smooth])
    assert out["U_cl_max_mm_s"] > 0 > out["U_cl_min_mm_s"]
    assert out["U_cl_min_mm_s"] == pytest.approx(-1e3, rel=0.1)  # -(r_max - r_eq) / tau just after ts
    assert out["theta_adv_deg"] == pytest.approx(110.0) and out["theta_rec_deg"] == pytest.approx(60.0)
    # at rest once |r - r_final| <= 2 sigma_r = H: (r_max - r_eq) exp(-dt / 0.5) <= H + r(end) - r_eq
    r_end = r[-1]
    t_rest = 1.0 + 0.5 * math.log(0.5 / (H - (r_end - 1.1)))
    assert t_rest - 1e3 / fps <= out["t_rest_ms"] <= t_rest + 1e3 / fps


def test_speed_of_a_quadratic_radius_and_its_uncertainty():
    t = np.arange(10) * 0.05  # ms
    r = 0.3 + 2.0 * t - 1.5 * t ** 2  # mm
    u, su = contact_line_speed(t, r, sigma_r_mm=0.0)
    exact = (2.0 - 3.0 * t) * 1e3
    assert np.allclose(u[1:-1], exact[1:-1], atol=1e-9)  # central differences are exact on a parabola
    assert np.all(np.abs(u - exact) <= su + 1e-9)  # the one-sided ends within their uncertainty
    assert abs(u[0] - exact[0]) > 0.5 * su[0]  # ... which is not a blanket
    with pytest.raises(LabkitError, match="increase"):
        contact_line_speed(t[::-1], r, 0.0)


def test_rebound_and_partial_rebound_of_a_recording():
    t, r, rows = _series()
    late = t > 3.0
    rb = {k: v.copy() for k, v in rows.items()}
    rb["detached"][late] = True
    rb["footprint_area_mm2"][late] = 0.0
    assert recording_surface(t, rb, H / 2)["outcome"] == "rebound"
    pr = {k: v.copy() for k, v in rows.items()}
    pr["airborne"][late] = 1
    assert recording_surface(t, pr, H / 2)["outcome"] == "partial_rebound"
    stray = {k: v.copy() for k, v in rows.items()}
    stray["airborne"][np.flatnonzero(late)[0]] = 1  # one frame is not a partial rebound
    assert recording_surface(t, stray, H / 2)["outcome"] == "deposition"
    none = {k: v.copy() for k, v in rows.items()}
    none["detached"][:] = True
    assert recording_surface(t, none, H / 2)["outcome"] == "no_contact"


# --------------------------------------------------------------------------- the impact model's footprint


@pytest.mark.parametrize("alpha", [0.0, 45.0, 90.0])
def test_impact_model_footprint_along_and_across_the_grooves(alpha):
    """Shares labkit's model: the PLA drop at rest has the elliptic footprint the model builds
    (contact radius rho[-1] stretched sx along the grooves, sy across)."""
    from labkit.synth.impact import sequence_for

    seq = sequence_for("PLA", alpha_deg=alpha)
    body = seq.shape_at(seq.t_spread_s + 6 * seq.capillary_time_s)
    assert np.allclose(body.zlo, 0.0)  # a flat wetted base: the footprint is the outline
    rc = float(body.rho[-1])
    s = frame_surface(body.mesh(), seq.D0_mm, voxel_mm=H, alpha_deg=alpha).values
    tol = 2 * (FOOTPRINT_CELLS * H + 0.05 * H)  # the cap's angle is ~70 deg: cot < 1
    assert abs(s["footprint_along_mm"] - 2 * rc * body.sx) <= tol
    assert abs(s["footprint_across_mm"] - 2 * rc * body.sy) <= tol
    assert s["footprint_along_mm"] / s["footprint_across_mm"] == pytest.approx(body.sx / body.sy, rel=0.01)
    if alpha == 0.0:  # grooves along the camera axis: the long extent is y
        assert s["footprint_y_mm"] == pytest.approx(s["footprint_along_mm"]) and s["beta_y"] > s["beta_x"]
    if alpha == 90.0:
        assert s["footprint_x_mm"] == pytest.approx(s["footprint_along_mm"]) and s["beta_x"] > s["beta_y"]
    assert abs(s["theta_mean_deg"] - seq.substrate.theta_eq_deg) <= 2.0


# --------------------------------------------------------------------------- stored with a run


def test_run_rows_and_summary_carry_the_surface_quantities(tmp_path):
    from labkit.analysis.runs import RunSpec, RunWriter, read_run, surface_frames
    from labkit.io.session import Session
    from labkit.recon.pipeline import FrameResult

    s = Session.create(tmp_path / "s.h5")
    spec = RunSpec("C", "0" * 64, {"fov_mm": 2.56, "z_bottom_mm": -0.2, "size_px": 128}, {"resolution": 128},
                   0.01, None, 4)
    w = RunWriter(s, "rec_00001", spec, (0, 3))
    w.begin()
    w.describe({"setup": {"D0_view_mm": 2.0, "view": {"fov_mm": 2.56, "z_bottom_mm": -0.2, "size_px": 128}}})
    frames = []
    for i, theta in enumerate((None, 90.0, 60.0)):
        fr = FrameResult(i, i * 1e-4, theta is not None, "" if theta else "no drop in the view")
        if theta:
            path = tmp_path / f"frame_{i:05d}.ply"
            cap(1.0, theta).export(path)
            fr.mesh_path = str(path)
            fr.contours = {"in_plane_xz": np.zeros((0, 2)), "out_of_plane_yz": np.zeros((0, 2))}
        frames.append(fr)
    w.store(frames)
    summary = w.finish()
    rows, stored = read_run(s, "rec_00001")
    assert np.isnan(rows["beta_A"][0]) and rows["components"][0] == 0  # the flagged frame
    assert rows["beta_A"][1] == pytest.approx(1.0, abs=0.01)  # 2 R sin 90 / D0
    assert rows["theta_mean_deg"][2] == pytest.approx(60.0, abs=math.degrees(0.5 * H / math.sin(math.radians(60))))
    with h5py.File(s.path, "r") as f:
        g = f[w.where]
        assert g["beta_A"].attrs["units"] == "1" and g["footprint_area_mm2"].attrs["units"] == "mm^2"
        assert g["detached"].dtype == bool
        c = f[f"{w.where}_contours"]
        assert list(c["footprint_xy"].attrs["columns"]) == ["x_mm", "y_mm"]
    assert s.sections(w.where, 2)["contact_angle_azimuth"].shape == (ANGLE_BINS, 2)
    for d in (summary, stored):
        assert d["surface"]["beta_max"] == pytest.approx(1.0, abs=0.01)
        assert d["surface"]["outcome"] == "deposition"
        assert d["surface_quantities"]["t_max_ms"][0] == "ms"
    sf = surface_frames(s, w.where)  # what `labkit reconstruct --json` adds per frame
    assert sf["frame"] == [0, 1, 2] and sf["ok"] == [False, True, True]
    assert sf["beta_A"][0] is None and sf["beta_A"][1] == pytest.approx(1.0, abs=0.01)  # NaN -> null
    assert sf["t_ms"] == pytest.approx([0.0, 0.1, 0.2])  # no frame rate known: the rows' t_s
    assert len(sf["U_cl_mm_s"]) == 2 and sf["U_cl_mm_s"][0] < 0  # r: 1.0 -> 0.87 mm in 0.1 ms
    json.dumps(sf, allow_nan=False)
