"""Shapes, impact sequences and the renderer against geometric optics."""

import json
import math

import numpy as np
import pytest
import trimesh

from labkit.errors import LabkitError
from labkit.synth import impact, shapes
from labkit.synth.optics import Camera, RigOptics, light_direction
from labkit.synth.render import pentagon_kernel, render


def _glare_centroid(channel, cam):
    w = channel * (channel > 0.5 * channel.max())
    yy, xx = np.mgrid[0:channel.shape[0], 0:channel.shape[1]]
    return cam.world_of((w * xx).sum() / w.sum(), (w * yy).sum() / w.sum())


@pytest.fixture(scope="module")
def sphere_render():
    cam = Camera.square(512, fov_mm=4.8, z_bottom_mm=-0.3)
    opt = RigOptics.paper(camera=cam, substrate=False)
    return render(shapes.Sphere(1.0, (0.0, 0.0, 1.5)), opt, spp=1, noise=False), cam, opt


def test_p0_glare_points_of_a_sphere(sphere_render):
    r, cam, opt = sphere_render
    expected = math.cos(math.radians(95.6) / 2)  # 0.672 R
    for k, side in ((0, +1), (1, -1)):  # red on the right, green on the left
        x, z = _glare_centroid(r.radiance[..., k], cam)
        dist = math.hypot(x, z - 1.5)
        assert abs(dist - expected) / cam.mm_per_px < 1.0  # within 1 px at 512^2
        assert np.sign(x) == side and z > 1.5  # towards its light (which is above, on that side)
        L = np.array(opt.lights[k].direction)
        src = -L
        # in the plane of scattering: the image direction of the point matches the source's (x, z)
        ang = math.degrees(math.atan2(z - 1.5, x) - math.atan2(src[2], src[0]))
        assert abs(ang) < 2.0


def test_p1_point_and_silhouette(sphere_render):
    r, cam, _ = sphere_render
    blue = r.radiance[..., 2] * r.mask
    x, z = _glare_centroid(blue, cam)
    assert math.hypot(x, z - 1.5) / cam.mm_per_px < 1.0
    radius_px = math.sqrt(r.mask.sum() / math.pi)
    assert abs(radius_px - 1.0 / cam.mm_per_px) < 0.5


def test_spheroid_glare_point_moves_with_its_axis():
    cam = Camera.square(512, fov_mm=4.8, z_bottom_mm=-0.3)
    opt = RigOptics.paper(camera=cam, substrate=False)
    L = np.array(opt.lights[0].direction)
    out = {}
    for a in (0.8, 1.2):
        sh = shapes.Spheroid(a, 1.0, (0.0, 0.0, 1.5))
        r = render(sh, opt, spp=1, noise=False)
        x, z = _glare_centroid(r.radiance[..., 0], cam)
        # analytic: the point where the surface normal bisects -L and the camera direction
        nvec = -L + np.array([0.0, -1.0, 0.0])
        nvec /= np.linalg.norm(nvec)
        # on x^2/a^2 + y^2/a^2 + z^2/b^2 = 1 the normal is (x/a^2, y/a^2, z/b^2): p = (n_x a^2, ., n_z b^2)/k
        p = np.array([nvec[0] * a * a, nvec[1] * a * a, nvec[2] * 1.0])
        p /= math.sqrt((p[0] ** 2 + p[1] ** 2) / a ** 2 + p[2] ** 2)
        assert abs(x - p[0]) / cam.mm_per_px < 1.0 and abs(z - 1.5 - p[2]) / cam.mm_per_px < 1.0
        out[a] = x
    assert out[1.2] > out[0.8]


def test_shadowgraph_only_has_no_glare():
    cam = Camera.square(64)
    r = render(shapes.Sphere(1.0, (0, 0, 1.5)), RigOptics.paper(camera=cam, lateral=False), noise=False)
    assert r.radiance[..., :2].max() == 0.0


def test_light_direction_angles():
    L = light_direction(95.6, 45.0, +1)
    assert math.degrees(math.acos(L @ np.array([0.0, -1.0, 0.0]))) == pytest.approx(95.6)
    assert math.degrees(math.asin(-L[2])) == pytest.approx(45.0)


def test_pentagon_kernel():
    k = pentagon_kernel(4.0)
    assert k.sum() == pytest.approx(1.0) and k.shape == (9, 9)
    assert not np.allclose(k, k.T)  # a pentagon, not a disc


@pytest.mark.parametrize("theta", [40.0, 90.0, 110.0])
def test_truncated_sphere_volume_and_inside(theta):
    body = shapes.truncated_sphere(4.85, theta)
    assert body.volume_mm3 == pytest.approx(4.85, rel=2e-3)  # piecewise-linear profile of a sphere
    m = body.mesh()
    assert m.is_watertight
    assert m.volume == pytest.approx(body.volume_mm3, rel=2e-3)
    pts = np.random.default_rng(0).uniform(m.bounds[0], m.bounds[1], (20000, 3))
    inside = body.contains(pts)
    box = np.prod(m.bounds[1] - m.bounds[0])
    assert inside.mean() * box == pytest.approx(body.volume_mm3, rel=0.05)


def test_revolved_body_volume_is_exact():
    # a cylinder of radius 1 and height 2 with a closing rim segment: closed form
    body = shapes.RevolvedBody(np.array([0.0, 1.0, 1.0 + 1e-9]), np.zeros(3), np.array([2.0, 2.0, 0.0]))
    assert body.volume_mm3 == pytest.approx(2 * math.pi, rel=1e-6)
    stretched = shapes.RevolvedBody(body.rho, body.zlo, body.zhi, sx=1.5, sy=0.5)
    assert stretched.volume_mm3 == pytest.approx(0.75 * 2 * math.pi, rel=1e-6)


def _counted_volume(shape, n: int = 48) -> float:
    """Volume of `shape` in mm^3 from its `contains` on an n^3 midpoint grid over its mesh's bounds.

    Independent of the shapes' analytic `volume_mm3` (which `shape_at` uses to set the volume, so
    comparing the two would hold by construction).
    """
    lo, hi = shape.mesh().bounds
    pad = 0.02 * (hi - lo)
    lo, hi = lo - pad, hi + pad
    axes = [lo[k] + (np.arange(n) + 0.5) * (hi[k] - lo[k]) / n for k in range(3)]
    pts = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    return float(shape.contains(pts).sum() * np.prod((hi - lo) / n))


@pytest.mark.parametrize("case", ["flat", "PLA", "PDMS"])
def test_impact_sequences_conserve_volume(case):
    seq = impact.sequence_for(case, U0_m_s=0.7, alpha_deg=45.0)
    for t in (-1e-3, 0.0, 0.5e-3, 2e-3, 5e-3, 11e-3):
        sh = seq.shape_at(t)
        # counted from the inside test, not from volume_mm3: a wrong volume formula fails here
        assert _counted_volume(sh) == pytest.approx(seq.volume_mm3, rel=0.04)
        m = sh.mesh()
        assert m.is_watertight
        assert m.volume == pytest.approx(seq.volume_mm3, rel=5e-3)
        if t >= 0:
            assert m.bounds[0, 2] >= -1e-9  # nothing below the substrate


def test_grooved_spreading_is_anisotropic():
    seq = impact.sequence_for("PLA", alpha_deg=90.0)  # grooves along x: wider in the image
    b = seq.shape_at(2e-3).mesh().bounds
    assert (b[1, 0] - b[0, 0]) > 1.05 * (b[1, 1] - b[0, 1])
    seq0 = impact.sequence_for("PLA", alpha_deg=0.0)
    b0 = seq0.shape_at(2e-3).mesh().bounds
    assert (b0[1, 1] - b0[0, 1]) > 1.05 * (b0[1, 0] - b0[0, 0])


def test_pdms_jet_pinches_off():
    seq = impact.sequence_for("PDMS")
    sh = seq.shape_at(11.5e-3)
    assert isinstance(sh, shapes.Union) and len(sh.bodies) == 2
    body, jet = sh.bodies
    # pinched off: the jet drop is a separate body above the sessile drop, not overlapping it
    assert jet.mesh().bounds[0, 2] > body.mesh().bounds[1, 2]
    assert 0 < jet.volume_mm3 < 0.1 * seq.volume_mm3
    # and the two together still hold the drop's volume, counted from their inside tests
    assert _counted_volume(sh, 64) == pytest.approx(seq.volume_mm3, rel=0.05)


def test_dimensionless_numbers():
    seq = impact.ImpactSequence(D0_mm=2.1, U0_m_s=0.7)
    assert seq.We == pytest.approx(998 * 0.49 * 2.1e-3 / 0.0728)
    assert seq.Re == pytest.approx(998 * 0.7 * 2.1e-3 / 1e-3)
    assert 1.5 < seq.beta_max < 2.2


def test_mesh_import_repair_and_refusal(tmp_path):
    sphere = trimesh.creation.icosphere(3, radius=1.0)
    sphere.export(tmp_path / "s.stl")
    shape = shapes.load_mesh(tmp_path / "s.stl")
    assert shape.volume_mm3 == pytest.approx(sphere.volume, rel=1e-6)
    assert shape.contains(np.array([[0, 0, 0], [2, 0, 0]])).tolist() == [True, False]
    opened = trimesh.Trimesh(sphere.vertices, sphere.faces[:-40])
    opened.export(tmp_path / "open.stl")
    with pytest.raises(LabkitError, match="not watertight"):
        shapes.load_mesh(tmp_path / "open.stl", repair=False)
    with pytest.raises(LabkitError, match="not found"):
        shapes.load_mesh(tmp_path / "missing.stl")


def test_rotation_and_scaling_keep_volume():
    base = impact.sequence_for("PLA").shape_at(3e-3)
    # counted, not taken from volume_mm3 (which ignores the yaw and so would hold by construction)
    assert _counted_volume(base.rotated(30.0)) == pytest.approx(base.volume_mm3, rel=0.04)
    assert base.scaled(1.1).volume_mm3 == pytest.approx(base.volume_mm3 * 1.331, rel=1e-9)
    p = np.array([[0.5, 0.2, 0.3]])
    assert base.rotated(90.0).contains(p @ np.array([[0, 1, 0], [-1, 0, 0], [0, 0, 1]]).T) == base.contains(p)


def test_render_sidecar_cli(tmp_path):
    from click.testing import CliRunner

    from labkit.cli import cli

    res = CliRunner().invoke(cli, ["synth", "render", "sphere", "--size", "64", "--out", str(tmp_path / "s.png"),
                                   "--json", "--spp", "1"])
    assert res.exit_code == 0, res.output
    side = json.loads((tmp_path / "s.json").read_text())
    assert side["camera"]["mm_per_px"] == pytest.approx(4.8 / 64)
    assert len(side["lights"]) == 2 and side["volume_mm3"] > 4.0


@pytest.mark.parametrize("case,aspect", [("PLA", None), ("PDMS", None), ("PLA", 1.3)])
def test_resting_footprint_has_the_substrates_aspect(case, aspect):
    """Default: the ratio of the two contact angles' cap radii; or the substrate's aspect_eq."""
    from dataclasses import replace

    sub = replace(impact.SUBSTRATES[case], aspect_eq=aspect)
    seq = impact.ImpactSequence(substrate=sub, alpha_deg=90.0)
    want = aspect or (impact._cap_contact_radius(seq.volume_mm3, sub.theta_parallel_deg)
                      / impact._cap_contact_radius(seq.volume_mm3, sub.theta_transversal_deg))
    body = seq.shape_at(0.2)  # long after the impact: at rest
    b = getattr(body, "bodies", [body])[0].mesh().bounds  # without PDMS's jet droplet
    assert (b[1, 0] - b[0, 0]) / (b[1, 1] - b[0, 1]) == pytest.approx(want, rel=0.02)


def test_dataset_case_with_its_own_anisotropy_and_clear_errors():
    """A case may set aspect_eq/aspect_spread; it reaches the shape, and bad cases are named."""
    from labkit.errors import LabkitError
    from labkit.synth.dataset import check_cases, sequence_of

    cases = check_cases([{"case": "PLA"}, {"case": "PLA", "aspect_eq": 1.4, "aspect_spread": 1.5}])
    assert cases[0]["U0_m_s"] == 0.7 and cases[0]["alpha_deg"] == 0.0
    plain, pinned = (sequence_of(c) for c in cases)
    assert pinned.substrate.aspect_eq == 1.4 and plain.substrate.aspect_eq is None
    b = pinned.shape_at(0.2)
    b = getattr(b, "bodies", [b])[0].mesh().bounds
    # alpha 0: the grooves, and the long axis, along the camera axis y
    assert (b[1, 1] - b[0, 1]) / (b[1, 0] - b[0, 0]) == pytest.approx(1.4, rel=0.02)
    with pytest.raises(LabkitError, match="grooved"):
        check_cases([{"case": "flat", "aspect_eq": 1.3}])
    with pytest.raises(LabkitError, match="unknown keys.*speed"):
        check_cases([{"case": "PLA", "speed": 0.7}])
    with pytest.raises(LabkitError, match="aspect_eq = 0.5"):
        check_cases([{"case": "PDMS", "aspect_eq": 0.5}])
    with pytest.raises(LabkitError, match="unknown case 'glass'"):
        check_cases([{"case": "glass"}])


def test_synth_dataset_cli_takes_a_cases_file(tmp_path):
    import json

    from click.testing import CliRunner

    from labkit.cli import cli

    bad = tmp_path / "bad.yaml"
    bad.write_text("- {case: flat, aspect_eq: 1.2}\n")
    r = CliRunner().invoke(cli, ["synth", "dataset", str(tmp_path / "ds"), "--cases", str(bad)])
    assert r.exit_code != 0 and "bad.yaml" in str(r.exception) and "grooved" in str(r.exception)
    assert not (tmp_path / "ds" / "manifest.json").exists()
    good = tmp_path / "cases.yaml"
    good.write_text("cases:\n  - {case: PDMS, U0_m_s: 0.8, aspect_eq: 1.3}\n")
    r = CliRunner().invoke(cli, ["synth", "dataset", str(tmp_path / "ds"), "--cases", str(good), "--size", "32",
                                 "--time-steps", "1", "--rotations", "2", "--points", "64", "--workers", "1"])
    assert r.exit_code == 0, r.output
    man = json.loads((tmp_path / "ds" / "manifest.json").read_text())
    assert man["config"]["cases"] == [{"case": "PDMS", "U0_m_s": 0.8, "alpha_deg": 0.0, "aspect_eq": 1.3}]
    # the training images' camera: thin-lens rays at 16 samples per pixel
    assert (man["config"]["aperture"], man["config"]["spp"]) == ("traced", 16)
    import h5py

    with h5py.File(tmp_path / "ds" / man["shards"][0]["file"]) as f:
        assert f.attrs["aspect_eq"] == 1.3 and f["counts_C"].shape == (2, 32, 32, 3)


def test_manifest_without_camera_keys_reads_as_the_old_renders(tmp_path):
    """A dataset rendered before the jittered samples and the traced aperture says neither in its
    manifest: it reads as what it was (the pixel centre, the overlap camera), so resuming it with
    today's defaults is refused rather than mixing two cameras in one folder."""
    from labkit.errors import ModelError
    from labkit.synth.dataset import DatasetConfig, build_dataset, load_manifest

    cfg = DatasetConfig(cases=[{"case": "flat", "U0_m_s": 0.7, "alpha_deg": 0.0}], time_steps=1, t_min_s=2e-3,
                        t_max_s=2e-3, rotations_axisymmetric=1, size_px=32, points=64, grid=16, spp=1,
                        aperture="overlap")
    build_dataset(tmp_path, cfg, workers=1)
    man = json.loads((tmp_path / "manifest.json").read_text())
    del man["config"]["spp"], man["config"]["aperture"]
    (tmp_path / "manifest.json").write_text(json.dumps(man))
    got = load_manifest(tmp_path)["config"]
    assert (got["spp"], got["aperture"]) == (1, "overlap")
    build_dataset(tmp_path, cfg, workers=1)  # the same options resume
    with pytest.raises(ModelError, match="another configuration"):
        build_dataset(tmp_path, DatasetConfig(**{**got, "aperture": "traced", "spp": 16}), workers=1)


def test_simulated_camera_records_through_the_traced_aperture(tmp_path):
    """CameraSettings.aperture reaches the renders: same drop, same noise seed, the two camera models
    give the same silhouette but not the same pixels, and the truth sidecar says which was used."""
    from labkit.io import photron
    from labkit.synth.camera import CameraSettings, record_impact, truth_path_for

    frames = {}
    for ap in ("overlap", "traced"):  # same spp and seeds: only the camera model differs
        st = CameraSettings(width=96, height=80, mm_per_px=0.04, substrate_row=70.0, frames=1,
                            pre_trigger_frames=0, aperture=ap, spp=4)
        hp = record_impact(tmp_path / ap, impact.sequence_for("flat"), st)
        assert json.loads(truth_path_for(hp).read_text())["camera"]["aperture"] == ap
        frames[ap] = np.asarray(photron.open(hp)[0], np.float64)
    blue = {k: f[..., 2] for k, f in frames.items()}
    dark = {k: b < 0.5 * np.median(b) for k, b in blue.items()}  # the drop's shadow
    assert dark["overlap"].sum() > 200
    assert (dark["overlap"] ^ dark["traced"]).sum() < 0.1 * dark["overlap"].sum()
    assert not np.array_equal(frames["overlap"], frames["traced"])
