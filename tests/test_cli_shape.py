"""The library's shape: the public API example, cheap
`import labkit`, no silent calibration fallbacks, and a clear message for each bad input."""

import json
import runpy
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml
from click.testing import CliRunner

from labkit.cli import cli, main
from labkit.errors import CalibrationError, LabkitError, SessionError
from labkit.io.session import Session

ROOT = Path(__file__).resolve().parents[1]
MM_PER_PX = 0.04


@pytest.fixture(scope="module")
def export(tmp_path_factory):
    """A simulated 58-frame export of a drop hitting SiOx (contact at frame 50), 0.04 mm/px."""
    from labkit.synth.camera import CameraSettings, record_impact
    from labkit.synth.impact import sequence_for

    d = tmp_path_factory.mktemp("shape_exp")
    st = CameraSettings(width=160, height=128, mm_per_px=MM_PER_PX, substrate_row=112.0, frames=58,
                        pre_trigger_frames=50)
    return record_impact(d / "drop", sequence_for("flat"), st, seed=1)


def _invoke(*args):
    return CliRunner().invoke(cli, [str(a) for a in args])


# ------------------------------------------------------------------ public API
def test_the_readme_api_example_runs(export, tiny_model, tmp_path, monkeypatch, capsys):
    """examples/api_session.py (the README's example) end to end on a simulated export."""
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(sys, "argv", ["api_session.py", str(export), str(tiny_model)])
    runpy.run_path(str(ROOT / "examples" / "api_session.py"), run_name="__main__")
    out = capsys.readouterr().out
    assert "58 frames of 160x128" in out and "contact at frame 50" in out
    s = Session(tmp_path / "run1.h5")
    (rid,) = [r["id"] for r in s.recordings()]
    meas = s.read_group(f"measurements/{rid}")[1]
    assert meas["U0_m_s"] == pytest.approx(0.7, rel=0.03)
    assert meas["mm_per_px_source"] == "calibration/scale (calibration target)"
    import labkit

    rows, summary = labkit.read_reconstruction(s, rid)
    assert sorted(rows["frame"]) == list(range(46, 58))
    assert summary["crosstalk_source"] == "synthetic sensor (simulated camera)"
    assert f"{int((rows['ok'] == 1).sum())} of 12 frames reconstructed" in out


def test_import_labkit_is_cheap_and_every_public_name_resolves():
    code = "import labkit, sys; print(sorted(m for m in ('torch', 'h5py', 'cv2', 'matplotlib') if m in sys.modules))"
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, check=True)
    assert r.stdout.strip() == "[]"
    import importlib

    for pkg in ("labkit", "labkit.io", "labkit.calib", "labkit.analysis", "labkit.recon", "labkit.synth",
                "labkit.hardware", "labkit.protocol"):
        m = importlib.import_module(pkg)
        assert m.__all__, pkg
        for name in m.__all__:
            assert getattr(m, name) is not None, f"{pkg}.{name}"
        with pytest.raises(AttributeError):
            m.no_such_name


# ------------------------------------------------------------------ no silent fallbacks
def _rig_dict(simulated, mm_per_px=None):
    cam = {"export_folder": "exports", "width": 48, "height": 40, "settle_s": 0.0, "export_timeout_s": 10}
    if mm_per_px is not None:
        cam["mm_per_px"] = mm_per_px
    return {"name": "test rig", "simulated": simulated,
            "dispenser": {"timeout_s": 0.4, "drop": {"step_ul": 1.6, "rate_ul_s": 20.0, "max_ul": 15}},
            "camera": cam, "simulation": {"camera_mode": "fast", "frames": 12, "pre_trigger_frames": 6}}


def test_the_rig_files_default_scale_is_not_passed_off_as_a_calibration(tmp_path):
    from labkit.analysis.session_ops import scale_with_source
    from labkit.config import load_rig
    from labkit.protocol.plan import session_rig_yaml

    def stored(**kw):
        p = tmp_path / "rig.yaml"
        p.write_text(yaml.safe_dump(_rig_dict(**kw)))
        return yaml.safe_load(session_rig_yaml(load_rig(p)))

    assert "mm_per_px" not in stored(simulated=False)["camera"]  # the model's 0.02 default is dropped
    assert stored(simulated=False, mm_per_px=0.013)["camera"]["mm_per_px"] == 0.013  # the file's own value
    assert stored(simulated=True)["camera"]["mm_per_px"] == 0.02  # the simulated camera renders at it
    s = Session.create(tmp_path / "s.h5", rig_yaml=yaml.safe_dump(stored(simulated=False)))
    with pytest.raises(CalibrationError, match="labkit calibrate scale"):
        scale_with_source(s)
    s2 = Session.create(tmp_path / "s2.h5", rig_yaml=yaml.safe_dump(stored(simulated=False, mm_per_px=0.013)))
    assert scale_with_source(s2) == (0.013, "rig file camera.mm_per_px")


def _colour_export(photron_dir, tmp_path):
    """A colour export of a real camera's frames (the ball fixture's, as three channels), named
    as a colour camera (a "-C" model) would write it."""
    from labkit.io import photron

    ball = photron.open(photron_dir / "ball_12bit.cihx")[:4].astype(np.uint16)
    rgb = np.stack([ball, (ball * 0.8).astype(np.uint16), (ball * 0.6).astype(np.uint16)], axis=-1)
    return photron.write(tmp_path / "colour" / "drop", rgb, fps=30000, bit_depth=36,
                         camera="FASTCAM Mini AX200 type 900K-C-16GB")


def test_real_colour_frames_are_not_unmixed_with_the_renderers_matrix(photron_dir, export, tmp_path):
    from labkit.analysis.session_ops import crosstalk_with_source

    colour = _colour_export(photron_dir, tmp_path)
    s = Session.create(tmp_path / "s.h5")
    sim, _ = s.add_recording(export)
    real, _ = s.add_recording(colour)
    mono_raw, _ = s.add_recording(photron_dir / "ball_12bit.cihx")  # Raw from a mono camera: no matrix
    assert "none needed" in crosstalk_with_source(s, mono_raw)[2]
    assert crosstalk_with_source(s, sim)[2] == "synthetic sensor (simulated camera)"
    with pytest.raises(CalibrationError, match=f"{real} is a colour recording.*labkit calibrate crosstalk"):
        crosstalk_with_source(s, real)
    r = _invoke("calibrate", "crosstalk", s.path, "--synthetic")
    assert r.exit_code == 0, r.output
    T, dark, source = crosstalk_with_source(s, real)
    assert source == "calibration/crosstalk" and dark == 20.0 and T[0, 1] == pytest.approx(0.10)
    assert s.read_group("calibration/crosstalk")[1]["source"] == "synthetic sensor (assumed, not measured)"
    r = _invoke("calibrate", "crosstalk", s.path, "--red", sim)
    assert isinstance(r.exception, LabkitError) and "missing --green, --blue" in str(r.exception)


# ------------------------------------------------------------------ bad input, clear messages
def test_bad_resolution_frames_and_demo_frames_are_usage_errors(export):
    from labkit.analysis.reconstruct import check_frames
    from labkit.recon.options import check_resolution

    r = _invoke("reconstruct", export, "--resolution", "100")
    assert r.exit_code == 2 and "32 x a power of two" in r.output and "Traceback" not in r.output
    r = _invoke("reconstruct", export, "--frames", "5:2")
    assert r.exit_code == 2 and "5:2: the range is reversed" in r.output
    r = _invoke("demo", "--frames", "0")
    assert r.exit_code == 2 and "--frames" in r.output and ">=60" in r.output
    r = _invoke("demo", "--resolution", "48")
    assert r.exit_code == 2 and "resolution 48" in r.output
    assert check_resolution(256) == 256
    with pytest.raises(LabkitError, match="resolution 100"):
        check_resolution(100)
    with pytest.raises(LabkitError, match="reversed"):
        check_frames((5, 2), 58, "rec_00001")
    with pytest.raises(LabkitError, match="outside the recording's 58 frames"):
        check_frames((70, 80), 58, "rec_00001")


def test_session_new_refuses_a_missing_folder(tmp_path):
    r = _invoke("session", "new", tmp_path / "nope" / "s.h5")
    assert isinstance(r.exception, SessionError) and "nope does not exist" in str(r.exception)
    assert not (tmp_path / "nope").exists()
    assert _invoke("session", "new", tmp_path / "s.h5").exit_code == 0


def test_measure_names_the_bad_recording_measures_the_others_and_exits_1(photron_dir, export, tmp_path):
    s = Session.create(tmp_path / "s.h5")
    good, _ = s.add_recording(export)
    bad, _ = s.add_recording(_colour_export(photron_dir, tmp_path))  # colour, and no crosstalk calibrated
    s.write_group("calibration/scale", {}, {"mm_per_px": MM_PER_PX, "source": "test"})
    r = CliRunner().invoke(cli, ["measure", str(s.path), "--json"])
    assert r.exit_code == 1
    assert isinstance(r.exception, LabkitError) and f"1 of 2 recording(s) not measured: {bad}" in str(r.exception)
    assert f"not measured: {bad}: " in r.stderr and "crosstalk" in r.stderr
    res = json.loads(r.stdout)
    assert list(res) == [good] and res[good]["contact_frame"] == 50
    assert res[good]["mm_per_px_source"] == "calibration/scale (test)"
    assert s.read_group(f"measurements/{good}")[1]["contact_frame"] == 50  # stored despite the other
    r = _invoke("measure", s.path, "--recording", good)
    assert r.exit_code == 0, r.output
    assert "calibration/scale (test)" in r.output and "synthetic sensor (simulated camera)" in r.output
    r = _invoke("measure", s.path, "--recording", "rec_09999")
    assert isinstance(r.exception, SessionError) and "rec_09999" in str(r.exception)


def test_reconstruct_without_out_says_no_meshes_were_written(export, tiny_model):
    r = _invoke("reconstruct", export, "--model", tiny_model, "--resolution", "32", "--mm-per-px", MM_PER_PX,
                "--frames", "50:52")
    assert r.exit_code == 0, r.output
    assert "meshes:  none written (give --out DIR" in r.output
    assert "labkit_out/session.h5 under /reconstruction/rec_00001/" in r.output.replace("\n", "")


def test_train_refuses_more_points_than_the_dataset_holds(tiny_dataset, tmp_path):
    r = _invoke("train", tiny_dataset, "--out", tmp_path / "run", "--epochs", "1")
    assert isinstance(r.exception, LabkitError)
    assert "--points 2048" in str(r.exception) and "holds 512 occupancy samples per image" in str(r.exception)
    assert not (tmp_path / "run").exists()


def test_user_text_is_printed_as_text_never_as_markup_or_terminal_codes(tmp_path, capsys):
    from labkit.io.photron_write import write

    hp = write(tmp_path / "odd[bold]name", np.zeros((2, 8, 8), np.uint16), fps=1000.0,
               header="cih", camera="cam [/] [bold]x\x1b[2J\x07")
    main(["inspect", str(hp)])
    out = capsys.readouterr().out
    assert "\x1b" not in out and "\x07" not in out
    assert "cam [/] [bold]x\\x1b[2J\\x07" in out and "odd[bold]name.cih" in out
    with pytest.raises(SystemExit) as e:
        main(["inspect", str(tmp_path / "no[/]such[red].cihx")])
    err = capsys.readouterr().err
    assert e.value.code == 1 and "no[/]such[red]" in err and err.count("\n") == 1

    s = Session.create(tmp_path / "s.h5")
    main(["session", "ingest", str(s.path), str(tmp_path), "--substrate", "PLA [/]"])
    main(["session", "list", str(s.path)])
    assert "PLA [/]" in capsys.readouterr().out


def test_run_prints_protocol_text_as_is_and_keeps_its_session_beside_the_exports(tmp_path):
    from labkit.protocol.plan import file_stem

    rigdir = tmp_path / "rigdir"
    rigdir.mkdir()
    rig = rigdir / "rig.yaml"
    rig.write_text(yaml.safe_dump(_rig_dict(simulated=True)))
    proto = rigdir / "p.yaml"
    proto.write_text("name: 'odd [/] name'\nsteps:\n  - prompt: {message: 'Mount [/] the [red]substrate'}\n")
    r = _invoke("run", proto, "--rig", rig, "--dry-run")
    assert r.exit_code == 0, r.output
    assert "odd [/] name" in r.output
    r = _invoke("run", proto, "--rig", rig, "--yes")
    assert r.exit_code == 0, r.output
    assert "Mount [/] the [red]substrate (auto-confirmed)" in r.output
    assert (rigdir / "exports" / "odd_name.h5").exists()
    assert not list(rigdir.glob("*.h5")) and not list(rigdir.glob(".*.lock"))
    assert "pixel scale: 0.02 mm/px (rig file camera.mm_per_px (simulated camera))" in r.output
    for name in ("../../..", "a/b", ".hidden", "nul\x00byte", ""):
        stem = file_stem(name)
        assert "/" not in stem and "\x00" not in stem and not stem.startswith(".") and stem
