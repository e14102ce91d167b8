"""Reconstruction pipeline on a simulated export: crop geometry, flags, HDF5 rows, resume."""

import hashlib
from pathlib import Path

import numpy as np
import pytest

import labkit
from labkit.analysis.reconstruct import reconstruct
from labkit.calib.substrate import fit_substrate_line
from labkit.errors import LabkitError
from labkit.io import photron
from labkit.io.session import Session
from labkit.recon.data import View
from labkit.recon.pipeline import make_crop
from labkit.recon.preprocess import shadow_mask, unmix
from labkit.synth.camera import CameraSettings, record_impact, truth_path_for
from labkit.synth.impact import sequence_for
from labkit.synth.optics import Camera, RigOptics, Sensor
from labkit.synth.render import render


@pytest.fixture(scope="module")
def export(tmp_path_factory):
    d = tmp_path_factory.mktemp("exp")
    st = CameraSettings(width=160, height=128, mm_per_px=0.04, substrate_row=112.0, frames=58, pre_trigger_frames=50)
    return record_impact(d / "drop", sequence_for("flat"), st, seed=1), st


def _empty(st):
    """A camera frame before the drop enters (the drop far above the view)."""
    from labkit.synth.shapes import Sphere

    return render(Sphere(0.1, (0.0, 0.0, 100.0)), RigOptics.paper(camera=st.camera()), noise=False).counts


def test_crop_matches_a_render_of_the_view(export):
    """Cropping the camera frame into the model's view equals rendering the view directly."""
    _, st = export
    T, dark = Sensor().crosstalk, Sensor().dark_counts
    view = View(4.8, -0.3, 64)
    shape = sequence_for("flat").shape_at(0.5e-3)
    line = fit_substrate_line(unmix(_empty(st), T, dark)[0][..., 2])
    crop = make_crop(view, st.mm_per_px, st.width / 2 - 0.5, line)  # world x = 0 at the centre column
    big = render(shape, RigOptics.paper(camera=st.camera()), noise=False)
    lights, _ = unmix(crop.apply(big.counts.astype(np.float32), 64), T, dark)
    got = shadow_mask(lights[..., 2], np.percentile(lights[..., 2], 95), view.substrate_row)
    want = render(shape, RigOptics.paper(camera=Camera.square(64, 4.8, -0.3)), noise=False).mask.copy()
    want[int(np.ceil(view.substrate_row)):] = False
    iou = (got & want).sum() / (got | want).sum()
    assert iou > 0.95


def test_reconstruct_flags_rows_and_resume(export, tiny_model, tmp_path):
    hp, st = export
    s = Session.create(tmp_path / "s.h5")
    s.write_group("calibration/scale", {}, {"mm_per_px": st.mm_per_px})
    rid, _ = s.add_recording(hp)
    summ = reconstruct(s, [rid], tiny_model, "C", 32, frames=(0, 58), out_dir=tmp_path / "m",
                       truth=truth_path_for(hp))[rid]
    arrays, attrs = s.read_group(f"reconstruction/{rid}/{summ['run']}")
    assert len(arrays["frame"]) == 58 and sorted(arrays["frame"]) == list(range(58))
    # the drop is above the view in the first frames and enters through its top border
    assert summ["flag_reasons"]["0"] == "no drop in the view"  # keyed by frame, as text (JSON)
    assert any("touches the border" in r for r in summ["flag_reasons"].values())
    # provenance names this very model file and this labkit (not merely some non-empty strings)
    assert attrs["model_sha256"] == hashlib.sha256(Path(tiny_model).read_bytes()).hexdigest()
    assert attrs["labkit_version"] == labkit.__version__ and attrs["resolution"] == 32
    assert np.isfinite(arrays["true_volume_mm3"][arrays["ok"] == 1]).all()  # evaluated against the truth given
    assert summ["V_GT_mm3"] == pytest.approx(sequence_for("flat").volume_mm3, rel=0.01)
    again = reconstruct(s, [rid], tiny_model, "C", 32, frames=(0, 58), truth=truth_path_for(hp))[rid]
    arrays2, _ = s.read_group(f"reconstruction/{rid}/{summ['run']}")
    assert len(arrays2["frame"]) == 58  # resumed: nothing redone
    # delta_V must be a number here (frames were reconstructed, V_GT is known): NaN == NaN proves nothing
    assert np.isfinite(summ["delta_V"]) and again["delta_V"] == pytest.approx(summ["delta_V"])
    # the summary of a call that had nothing left to do still covers the whole run
    assert again["reconstructed"] == summ["reconstructed"] > 0
    assert again["seconds_per_frame"] == pytest.approx(summ["seconds_per_frame"])


def test_measure_cli_on_bare_export(export, tmp_path):
    from click.testing import CliRunner

    from labkit.cli import cli

    hp, st = export
    r = CliRunner().invoke(cli, ["measure", str(hp), "--mm-per-px", str(st.mm_per_px), "--out", str(tmp_path), "--json"])
    assert r.exit_code == 0, r.output
    import json

    d = json.loads(r.output)["rec_00001"]
    assert d["U0_m_s"] == pytest.approx(0.7, rel=0.03) and d["substrate_line"]["confidence"] > 0.9
    assert Session(tmp_path / "session.h5").read_group("measurements/rec_00001")[1]["contact_frame"] == 50


def test_report_groups_by_substrate_and_alpha(export, tiny_model, tmp_path):
    from labkit.report import write_report

    hp, st = export
    s = Session.create(tmp_path / "s.h5")
    s.write_group("calibration/scale", {}, {"mm_per_px": st.mm_per_px})
    rid, _ = s.add_recording(hp, {"substrate": "SiOx", "alpha_deg": 0.0})
    reconstruct(s, [rid], tiny_model, "C", 32, frames=(40, 58))
    groups, csv_path, png = write_report(s, tmp_path / "rep")
    assert len(groups) == 1 and groups[0]["substrate"] == "SiOx" and groups[0]["recordings"] == 1
    assert csv_path.read_text().startswith("variant,substrate,alpha_deg") and png.exists()


def test_reconstruct_cli_writes_plots_and_refuses_frames_outside(export, tiny_model, tmp_path):
    import json

    from click.testing import CliRunner

    from labkit.cli import cli

    hp, st = export
    args = ["reconstruct", str(hp), "--model", str(tiny_model), "--resolution", "32", "--mm-per-px",
            str(st.mm_per_px), "--out", str(tmp_path / "r")]
    r = CliRunner().invoke(cli, args + ["--frames", "50:58", "--json"])
    assert r.exit_code == 0, r.output
    d = json.loads(r.stdout)["rec_00001"]  # the progress bar goes to stderr
    assert d["reconstructed"] > 0
    for p in d["plots"]:
        assert p.endswith(".png") and (tmp_path / "r" / p.split("/")[-1]).stat().st_size > 5000
    r = CliRunner().invoke(cli, args + ["--frames", "70:80"])
    assert isinstance(r.exception, LabkitError) and "outside the recording's 58 frames" in str(r.exception)


def _shadowgraph(H, W, line, drop=None, hemisphere=None, ss=4, seed=0):
    """A 12-bit mono shadowgraph drawn with numpy alone (not labkit's renderer): bright backlight,
    dark substrate below row `line`, a dark ellipse `drop` = (col, row, a, b) px with a bright
    centre, or a `hemisphere` = (col, R) px standing on the line."""
    o = (np.arange(ss) + 0.5) / ss - 0.5
    y = (np.arange(H)[:, None] + o).ravel()[:, None]
    x = (np.arange(W)[:, None] + o).ravel()[None, :]
    cover = np.zeros((H * ss, W * ss))
    spot = np.zeros_like(cover)
    if drop is not None:
        cx, cy, a, b = drop
        cover = (((x - cx) / a) ** 2 + ((y - cy) / b) ** 2 <= 1).astype(float)
        spot = (((x - cx) / (0.15 * a)) ** 2 + ((y - cy) / (0.15 * b)) ** 2 <= 1).astype(float)
    if hemisphere is not None:
        cx, R = hemisphere
        cover = (((x - cx) ** 2 + (y - line) ** 2 <= R * R) & (y < line)).astype(float)
    below = (y >= line) * np.ones_like(x)
    cover, spot, below = (v.reshape(H, ss, W, ss).mean((1, 3)) for v in (cover, spot, below))
    bg, dark = 0.75, 0.012
    img = bg - (bg - dark) * cover
    img = np.maximum(img, 0.5 * bg * spot)  # the backlight seen through the drop's centre
    img = img * (1 - below) + dark * below
    img += np.random.default_rng(seed).normal(0, 0.003, img.shape)
    return np.round(np.clip(img, 0, 1) * 4095).astype(np.uint16)


@pytest.fixture(scope="module")
def flying_export(tmp_path_factory):
    """A 0.6 mm drop 30 px across, 8 D0 above the substrate line on its axis, then 5 D0 above it
    12 px to the right of the axis, then resting on the substrate (3 frames)."""
    H, W, line, mpp, D0 = 400, 96, 360.0, 0.02, 0.6
    R = 0.5 * D0 / mpp
    frames = np.stack([_shadowgraph(H, W, line, drop=(47.8, line - 16 * R - R, R, R), seed=1),
                       _shadowgraph(H, W, line, drop=(59.8, line - 10 * R - R, R, R), seed=3),
                       _shadowgraph(H, W, line, hemisphere=(47.8, R * 2 ** (1 / 3)), seed=2)])
    hp = photron.write(tmp_path_factory.mktemp("fly") / "fly", frames, fps=4000.0, bit_depth=12)
    return hp, {"mm_per_px": mpp, "D0_mm": D0, "gap_mm": (16 * R * mpp, 10 * R * mpp), "x_mm": (0.0, 12 * mpp)}


def test_drop_high_above_the_substrate_gets_its_own_view(flying_export, tmp_path):
    """A drop far above the line is reconstructed in a view lifted to it, at its true height in
    world mm; the drop resting on the substrate keeps the view standing on the line."""
    import trimesh

    from labkit.recon.infer import load_model
    from labkit.recon.options import ReconOptions
    from labkit.recon.pipeline import prepare_sequence, reconstruct_recording

    hp, g = flying_export
    model = load_model("bundled-E")
    opts = ReconOptions(resolution=32, coarse=32)
    res = reconstruct_recording(photron.open(hp), model, g["mm_per_px"], opts, out_dir=tmp_path)
    tol = max(res.view.fov_mm / 32, 2 * g["mm_per_px"])  # a grid cell (mm) or two camera pixels
    V = np.pi / 6 * g["D0_mm"] ** 3
    for fr, gap, x in zip(res.frames, g["gap_mm"], g["x_mm"]):
        assert fr.ok, fr.reason
        (x0, _, z0), (x1, _, z1) = trimesh.load(fr.mesh_path).bounds
        assert z0 == pytest.approx(gap, abs=tol) and z1 == pytest.approx(gap + g["D0_mm"], abs=tol)
        assert 0.5 * (x0 + x1) == pytest.approx(x, abs=tol)
        assert fr.volume_mm3 == pytest.approx(V, rel=0.1)
    assert res.frames[2].ok, res.frames[2].reason
    prep = prepare_sequence(photron.open(hp), model, g["mm_per_px"], None, opts)
    assert prep.placement(0).flight is not None and prep.placement(0).view.z_bottom_mm > 0
    standing = prep.placement(2)
    assert standing.flight is None and standing.view == prep.view and prep.view.z_bottom_mm < 0
    fixed = prepare_sequence(photron.open(hp), model, g["mm_per_px"], None, opts.replace(scale_free=False))
    assert fixed.flights == {} and fixed.placement(0).view == model.view  # --fixed-view: always standing


def test_flight_crop_and_frame_to_world_agree_on_a_tilted_line():
    """A flying view's crop puts its centre where frame_to_world says the drop is, tilt included."""
    from labkit.calib.substrate import SubstrateLine
    from labkit.recon.sequence import Flight, flight_view, frame_to_world

    line = SubstrateLine(300.0, 0.05, 0.1, 1.0)
    view = flight_view(View(1.2, -0.075, 64), 0.5, Flight(0.3, 2.0, 1.7))
    crop = make_crop(view, 0.01, 100.0, line, x_mm=0.3)
    col, row = crop.matrix @ np.array([31.5, 31.5, 1.0])  # the view's centre in the frame
    x, z = frame_to_world(line, 100.0, 0.01, col, row)
    assert x == pytest.approx(0.3, abs=1e-9) and z == pytest.approx(view.z_center, abs=1e-9)
    # the drop's centre (z 2.0 mm) lies (1/3 + 1/2) D0 above where the standing view has z = 0, to
    # the nearest view pixel (1.2 / 64 mm), so that the substrate line stays on a row's edge
    assert 2.0 - view.z_bottom_mm == pytest.approx((1 / 3 + 0.5) * 0.5 + 0.075, abs=0.5 * 1.2 / 64 + 1e-9)
    for z in np.linspace(0.6, 3.0, 37):
        row = flight_view(View(1.2, -0.075, 64), 0.5, Flight(0.0, float(z), float(z) - 0.25)).substrate_row
        assert row == pytest.approx(round(row), abs=1e-6), z
