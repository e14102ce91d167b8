"""The renderer at the contact line: creased normals, the substrate, internally reflected light."""

import math

import numpy as np
import pytest

from labkit.synth import impact, shapes
from labkit.synth.glare import glare_points, match
from labkit.synth.optics import Camera, RigOptics
from labkit.synth.render import _collect, crease_normals, render


@pytest.fixture(scope="module")
def cap():
    """A 45 deg sessile cap: the free surface meets the flat base at a known angle."""
    return shapes.truncated_sphere(4.85, 45.0)


def test_base_normal_is_exactly_down(cap):
    mesh = cap.mesh()
    cn, wet = crease_normals(mesh)
    assert wet.sum() >= 100  # the base fan
    assert np.all(cn[wet] == np.array([0.0, 0.0, -1.0]))
    # only faces on z = 0 with a downward normal are wetted
    assert np.all(np.abs(mesh.vertices[mesh.faces[wet]][..., 2]) <= 1e-6)
    spread = impact.sequence_for("flat").shape_at(1.5e-3).mesh()
    cn, wet = crease_normals(spread)
    assert wet.any() and np.all(cn[wet] == np.array([0.0, 0.0, -1.0]))


def test_no_normal_is_smoothed_across_the_contact_line(cap):
    mesh = cap.mesh()
    cn, wet = crease_normals(mesh)
    on_line = np.intersect1d(mesh.faces[wet].ravel(), mesh.faces[~wet].ravel())
    assert len(on_line) == cap.n_theta  # the contact-line ring
    free_corners = np.isin(mesh.faces, on_line) & ~wet[:, None]
    n = cn[free_corners]
    # the free surface at the contact line of a 45 deg cap: normal 45 deg from +z, pointing out
    tilt = np.degrees(np.arccos(n[:, 2]))
    assert np.all(np.abs(tilt - 45.0) < 3.0), (tilt.min(), tilt.max())
    # trimesh's plain vertex normals (what the renderer used before) tilt them towards -z
    old = mesh.vertex_normals[on_line]
    assert np.degrees(np.arccos(old[:, 2])).min() > 60.0


def test_downward_rays_meet_the_substrate():
    opt = RigOptics.paper(camera=Camera.square(32), substrate_reflectance=0.25)
    p = np.array([[0.0, 0.0, 0.05], [0.0, 0.0, 0.05]])
    d = np.array([[0.0, math.cos(0.01), -math.sin(0.01)], [0.0, math.cos(0.01), math.sin(0.01)]])
    got = _collect(opt, p, d)
    # 0.57 deg off the axis the lens's whole cone (2.2 deg) still lies inside the backlight's disc (3 deg)
    assert got[1, 2] == pytest.approx(opt.backlight)
    assert got[0, 2] == pytest.approx(0.25 * got[1, 2])  # the substrate's mirror image, its reflectance
    opt.substrate = False
    assert _collect(opt, p, d)[0, 2] == pytest.approx(got[1, 2])


def test_rays_into_the_substrate_end_there():
    """Light through the wetted base: absorbed (black substrate) < reflected < TIR (drop in air)."""
    shape = impact.sequence_for("flat").shape_at(1.8e-3)  # a spreading lamella
    cam = Camera.square(96)
    z = cam.world_of(np.zeros(96), np.arange(96))[1]
    energy = {}
    for key, kw in (("black", dict(substrate_reflectance=0.0)), ("mirror", dict(substrate_reflectance=0.6)),
                    ("air", dict(substrate=False))):
        r = render(shape, RigOptics.paper(camera=cam, lateral=False, **kw), noise=False)
        near = r.mask & (z[:, None] < 0.3)
        energy[key] = float(r.radiance[..., 2][near].sum())
    # a black substrate takes (nearly) all the light that the base's TIR sends back up in air
    assert energy["black"] < 0.01 * energy["air"]
    assert energy["black"] < energy["mirror"] < energy["air"]


def test_internal_reflections_add_light_and_bounces_are_bounded():
    shape = impact.sequence_for("flat").shape_at(1.8e-3)
    cam = Camera.square(64)
    one = render(shape, RigOptics.paper(camera=cam, lateral=False, substrate_reflectance=0.3, max_bounces=1),
                 noise=False)
    many = render(shape, RigOptics.paper(camera=cam, lateral=False, substrate_reflectance=0.3), noise=False)
    m = one.mask
    assert many.radiance[..., 2][m].sum() > 1.3 * one.radiance[..., 2][m].sum()
    assert np.all(many.radiance[..., 2][m] <= 1.05 * RigOptics().backlight)  # no energy made up


def test_sphere_on_the_rig_keeps_the_glare_point_geometry():
    """DESIGN.md: the p=0 point at R cos(theta/2) from the centre, the p=1 point at the centre."""
    cam = Camera.square(256, fov_mm=4.8, z_bottom_mm=-0.3)
    r = render(shapes.Sphere(1.0, (0.0, 0.0, 1.5)), RigOptics.paper(camera=cam), noise=False)
    want = math.cos(math.radians(95.6) / 2)
    for k in (0, 1):
        g = glare_points(r.radiance[..., k], rel=0.5)[0]
        x, z = cam.world_of(g.col, g.row)
        assert abs(math.hypot(x, z - 1.5) - want) / cam.mm_per_px < 1.0
    g = glare_points(r.radiance[..., 2], region=r.mask, rel=0.5)[0]
    x, z = cam.world_of(g.col, g.row)
    assert math.hypot(x, z - 1.5) / cam.mm_per_px < 1.0


def test_glare_point_detection_and_matching():
    yy, xx = np.mgrid[0:40, 0:50]
    img = np.exp(-((xx - 12.3) ** 2 + (yy - 20.0) ** 2) / 4.0) + 0.5 * np.exp(-((xx - 35.0) ** 2 + (yy - 8.6) ** 2) / 4.0)
    pts = glare_points(img, rel=0.1)
    assert len(pts) == 2 and pts[0].peak > pts[1].peak
    assert pts[0].col == pytest.approx(12.3, abs=0.05) and pts[1].row == pytest.approx(8.6, abs=0.1)
    shifted = glare_points(np.roll(img, 1, axis=1), rel=0.1)
    pairs = match(shifted, pts)
    assert [round(p["distance_px"], 2) for p in pairs] == [1.0, 1.0]
    assert match([], pts)[0]["distance_px"] is None


def test_turned_mesh_carries_the_crease_normals():
    from labkit.synth.render import turned_mesh

    body = impact.sequence_for("PLA").shape_at(1.5e-3)
    mesh, normals = turned_mesh(body.mesh(), 37.0)
    want, wet = crease_normals(body.rotated(37.0).mesh())
    got, got_wet = mesh.metadata["labkit_crease_normals"]
    assert np.array_equal(got_wet, wet) and np.abs(got - want).max() < 1e-9
    assert np.allclose(mesh.vertices, body.rotated(37.0).mesh().vertices, atol=1e-12)


def test_sub_pixel_samples_count_a_thin_feature_by_its_area():
    """The substrate's edge crosses pixel row 50 at 0.4 px below its centre, so 90 % of that row's
    pixels sees the backlight. Cell centres of a fixed 8 x 8 grid would give 7/8 = 0.875 (what made a
    2 um sliver at the contact line a glare point 20x too bright); samples jittered in their cells
    give the area, and the same seed gives the same image."""
    cam = Camera.square(64, fov_mm=1.6, z_bottom_mm=-0.3275)  # z = 0 at row 50.4
    opt = RigOptics.paper(camera=cam)
    drop = shapes.Sphere(0.1, (0.0, 0.0, 1.0))
    a = render(drop, opt, spp=64, noise=False, counts=False, seed=3)
    row = a.radiance[50, :, 2] / opt.backlight
    assert row.mean() == pytest.approx(0.9, abs=0.008)
    assert (a.radiance[49, :, 2] == opt.backlight).all() and not a.radiance[51, :, 2].any()
    again = render(drop, opt, spp=64, noise=False, counts=False, seed=3)
    np.testing.assert_array_equal(a.radiance, again.radiance)
    centre = render(drop, opt, spp=1, noise=False, counts=False)  # spp 1: the pixel centre, as before
    assert (centre.radiance[50, :, 2] == opt.backlight).all()


def test_fresnel_reflectance_known_values():
    from labkit.synth.render import fresnel_reflectance

    # normal incidence: ((n1 - n2) / (n1 + n2))^2; water over PLA
    assert fresnel_reflectance(np.array([1.0]), 1.333, 1.46)[0] == pytest.approx((0.127 / 2.793) ** 2, rel=1e-6)
    # an absorbing solid at normal incidence: ((n - 1)^2 + k^2) / ((n + 1)^2 + k^2)
    n = complex(3.88, 0.019)
    want = ((n.real - 1) ** 2 + n.imag ** 2) / ((n.real + 1) ** 2 + n.imag ** 2)
    assert fresnel_reflectance(np.array([1.0]), 1.0, n)[0] == pytest.approx(want, rel=1e-6)
    # beyond the critical angle of water in air: total internal reflection
    assert fresnel_reflectance(np.array([math.cos(math.radians(60))]), 1.333, 1.0)[0] == pytest.approx(1.0)
    # grazing incidence reflects everything, and the curve rises monotonically towards it
    r = fresnel_reflectance(np.linspace(1.0, 0.0, 50), 1.333, 1.46)
    assert r[-1] == pytest.approx(1.0) and np.all(np.diff(r) >= -1e-12)


def test_disc_overlap_geometry():
    from labkit.synth.render import disc_overlap

    r = 2.0
    # two equal discs one radius apart: r^2 (2 pi / 3 - sqrt(3) / 2)
    assert disc_overlap(np.array([r]), r, r)[0] == pytest.approx(r * r * (2 * math.pi / 3 - math.sqrt(3) / 2))
    # a small disc inside a large one: its own area; apart: nothing
    assert disc_overlap(np.array([0.5]), 3.0, 1.0)[0] == pytest.approx(math.pi)
    assert disc_overlap(np.array([4.01]), 3.0, 1.0)[0] == 0.0
    # continuous across the point where the small disc starts to leave the large one
    a = disc_overlap(np.array([2.0 - 1e-6, 2.0 + 1e-6]), 3.0, 1.0)
    assert abs(a[0] - a[1]) < 1e-4


def test_wetted_base_reflects_the_backlight_by_fresnel():
    """A thin lamella on PLA: the backlight's strongest point sits just above the wetted base (the
    backlight reflected at grazing incidence by the water-PLA interface, seen through the rim);
    a black base has none."""
    from scipy import ndimage

    drop = impact.sequence_for("PLA").shape_at(3e-3).mesh()
    cam = Camera.square(128)
    fres = render(drop, RigOptics.paper(camera=cam, substrate_material="PLA"), spp=4, noise=False, counts=False)
    black = render(drop, RigOptics.paper(camera=cam, substrate_reflectance=0.0), spp=4, noise=False, counts=False)
    inside = ndimage.binary_erosion(fres.mask, iterations=1)
    _, z_rows = cam.world_of(0.0, np.arange(128))
    near_base = inside & (z_rows < 0.3)[:, None]
    b_fres = fres.radiance[..., 2][near_base].max()
    assert b_fres > 0.1 * RigOptics().backlight
    assert black.radiance[..., 2][near_base].max() < 0.02 * b_fres
    # the brightest blue inside the drop is that point
    assert fres.radiance[..., 2][inside].max() == pytest.approx(b_fres)


def test_dry_substrate_reflects_by_fresnel_for_air_over_it():
    from labkit.synth.render import fresnel_reflectance

    opt = RigOptics.paper(camera=Camera.square(32), lateral=False, substrate_material="SiOx")
    p = np.array([[0.0, 0.0, 0.05], [0.0, 0.0, 0.05]])
    a = math.radians(2.0)
    d = np.array([[0.0, math.cos(a), -math.sin(a)], [0.0, math.cos(a), math.sin(a)]])
    got = _collect(opt, p, d)
    want = fresnel_reflectance(np.array([math.sin(a)]), 1.0, complex(3.88, 0.019))[0]
    assert got[0, 2] == pytest.approx(want * got[1, 2])
    assert 0.7 < want < 1.0  # a wafer at grazing incidence is nearly a mirror


def test_refined_samples_keep_contact_line_points_near_the_converged_render():
    """The training setting (4 jittered samples and adaptive refinement) puts every glare point of
    the lateral LEDs within 1 px of a 256-sample render; one sample per pixel makes spikes."""
    from scipy import ndimage

    from labkit.synth.glare import glare_points, match

    drop = impact.sequence_for("PDMS").shape_at(1.8e-3).mesh()
    opt = RigOptics.paper(camera=Camera.square(128), substrate_material="PDMS")
    ref = render(drop, opt, spp=256, noise=False, counts=False, seed=5).radiance
    got = render(drop, opt, spp=4, noise=False, counts=False, seed=1).radiance
    for ch in (0, 1):
        a = glare_points(ndimage.gaussian_filter(ref[..., ch], 0.7), min_area=1)
        b = glare_points(ndimage.gaussian_filter(got[..., ch], 0.7), min_area=1)
        pairs = match(b, a, max_px=3.0)
        assert pairs and all(p["distance_px"] is not None and p["distance_px"] <= 1.0 for p in pairs), pairs


# ---------------------------------------------------------------- the traced aperture
def _fingerprint(r) -> str:
    import hashlib

    return hashlib.sha256(r.radiance.tobytes() + r.counts.tobytes() + r.mask.tobytes()).hexdigest()[:16]


def test_default_aperture_is_unchanged_by_the_traced_option():
    """The default ("overlap") renders are bit-identical to those made before the traced aperture
    existed (the training datasets and bundled models were made with them): fingerprints recorded
    then, for a thin lamella on SiOx at 4 spp (jitter, refinement) and on black at 1 spp."""
    mesh = impact.sequence_for("flat", U0_m_s=0.7, alpha_deg=0.0).shape_at(2.2e-3).mesh()
    want = {("SiOx", 4): ("94a24f599760e363", 2933.29541015625), ("black", 1): ("e9707f833f2b3d5a", 2930.8798828125)}
    for (mat, spp), (fp, total) in want.items():
        opt = RigOptics.paper(camera=Camera.square(64), substrate_material=mat)
        r = render(mesh, opt, spp=spp, noise=True, seed=3)
        assert float(r.radiance.sum()) == pytest.approx(total, rel=1e-6)
        assert _fingerprint(r) == fp
        assert _fingerprint(render(mesh, opt, spp=spp, noise=True, seed=3, aperture="overlap")) == fp


def test_unknown_aperture_is_refused(cap):
    with pytest.raises(ValueError, match="aperture"):
        render(cap, RigOptics.paper(camera=Camera.square(16)), aperture="pinhole")


def test_traced_sphere_in_air_keeps_the_glare_point_geometry():
    """Both apertures put the p=0 points of an isolated sphere at R cos(theta/2) from its centre,
    and the background at the backlight's radiance (the cone lies inside the backlight's disc)."""
    cam = Camera.square(128, fov_mm=4.8, z_bottom_mm=-0.3)
    opt = RigOptics.paper(camera=cam, substrate=False)
    sphere = shapes.Sphere(1.0, (0.0, 0.0, 1.5))
    want = math.cos(math.radians(95.6) / 2)
    for aperture in ("overlap", "traced"):
        r = render(sphere, opt, spp=16, noise=False, counts=False, aperture=aperture)
        for k in (0, 1):
            g = glare_points(r.radiance[..., k], rel=0.3, smooth_px=0.7, min_area=1)[0]
            x, z = cam.world_of(g.col, g.row)
            assert abs(math.hypot(x, z - 1.5) - want) / cam.mm_per_px < 0.5, aperture
        far = ~r.mask
        far[45:115, 29:99] = False  # the sphere (rows 53-106, cols 37-90) and 8 px about it
        assert np.all(np.abs(r.radiance[..., 2][far] - opt.backlight) < 1e-6), aperture


def test_traced_aperture_shows_the_substrate_mirror_image():
    """On a mirror-like SiOx wafer rays of the cone aimed below z = 0 meet the dry top in front of
    the drop and see the drop's glare points mirrored there; a substrate that reflects nothing
    shows nothing below z = 0, nor does the overlap aperture (its rays along +y never meet the top)."""
    shape = impact.sequence_for("flat", U0_m_s=0.7, alpha_deg=0.0).shape_at(2.2e-3)
    cam = Camera.square(96, z_bottom_mm=-0.6)
    z = cam.world_of(np.zeros(96), np.arange(96))[1]
    below = z < -0.12  # deeper than the defocus blur of the lamella's front (<= 0.1 mm)
    got = {}
    for key, kw, ap in (("sio", dict(substrate_material="SiOx"), "traced"),
                        ("none", dict(substrate_reflectance=0.0), "traced"),
                        ("overlap", dict(substrate_material="SiOx"), "overlap")):
        r = render(shape, RigOptics.paper(camera=cam, **kw), spp=16, noise=False, counts=False, aperture=ap,
                   refine=False, seed=0)
        got[key] = r.radiance[below].sum((0, 1))
    sio_below, none_below, ov_below = got["sio"], got["none"], got["overlap"]
    assert np.all(none_below == 0.0) and np.all(ov_below == 0.0)
    # the LEDs' points, mirrored: seen only by the steepest rays of the cone, so spp 16
    assert sio_below[0] + sio_below[1] > 0.0
    assert sio_below[2] > 1.0  # the backlight reflected in the dry top


def test_traced_aperture_adds_no_depth_blur(cap):
    """The traced rays carry the defocus: the camera's image-space blur is not applied on top."""
    cam = Camera.square(48)
    sharp = render(cap, RigOptics.paper(camera=cam), spp=4, noise=False, counts=False, aperture="traced")
    cam_b = Camera.square(48, blur_px_per_mm=3.0)
    blurred = render(cap, RigOptics.paper(camera=cam_b), spp=4, noise=False, counts=False, aperture="traced")
    assert np.array_equal(sharp.radiance, blurred.radiance)
    over = render(cap, RigOptics.paper(camera=cam_b), spp=4, noise=False, counts=False)
    assert not np.array_equal(over.radiance, render(cap, RigOptics.paper(camera=cam), spp=4, noise=False,
                                                    counts=False).radiance)
