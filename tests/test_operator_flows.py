"""Operator flows (issue 15.4): closed stdin asks for --yes, the demo's own resume hint, singular or
ill-conditioned crosstalk refused with its condition number, calibrations listed and removed."""

import numpy as np
import pytest
import yaml
from click.testing import CliRunner

from labkit.analysis.session_ops import crosstalk_with_source
from labkit.calib.admin import list_calibrations, remove_calibration
from labkit.calib.crosstalk import check_conditioning, estimate_crosstalk
from labkit.cli import cli
from labkit.errors import CalibrationError, LabkitError, SessionError
from labkit.io.session import Session


def _rig_file(tmp_path):
    data = {"name": "op rig", "simulated": True,
            "dispenser": {"timeout_s": 0.4, "drop": {"step_ul": 1.6, "rate_ul_s": 20.0, "max_ul": 15}},
            "camera": {"export_folder": "exports", "width": 48, "height": 40, "mm_per_px": 0.1, "settle_s": 0.0,
                       "export_timeout_s": 10},
            "simulation": {"camera_mode": "fast", "frames": 12, "pre_trigger_frames": 6}}
    p = tmp_path / "rig.yaml"
    p.write_text(yaml.safe_dump(data))
    return p


def test_closed_stdin_without_yes_says_pass_yes(tmp_path):
    proto = tmp_path / "p.yaml"
    proto.write_text("name: prompted\nsteps:\n  - prompt: {message: Mount the substrate}\n"
                     "  - drop_series: {drops: 1}\n")
    r = CliRunner().invoke(cli, ["run", str(proto), "--rig", str(_rig_file(tmp_path)),
                                 "--session", str(tmp_path / "s.h5")], input=None)
    assert r.exit_code == 1 and isinstance(r.exception, LabkitError)  # main() prints it as one line
    assert "stdin is closed" in str(r.exception) and "pass --yes" in str(r.exception)
    assert "EOF when reading a line" not in str(r.exception)


def test_resume_hint_is_the_callers(tmp_path):
    from labkit.config import load_rig
    from labkit.hardware.rig import open_rig
    from labkit.protocol.runner import Runner
    from labkit.protocol.schema import load_protocol

    proto = tmp_path / "p.yaml"
    proto.write_text("name: hint\nsteps:\n  - drop_series: {drops: 2}\n")
    rig = open_rig(load_rig(_rig_file(tmp_path)))

    def interrupt(k, n, uid):
        raise KeyboardInterrupt
    runner = Runner(load_protocol(proto), rig, Session.create(tmp_path / "s.h5"), confirm=lambda m: None,
                    log=lambda m: None, progress=interrupt, resume_hint="Run `labkit demo` again to continue.")
    with pytest.raises(LabkitError) as e:
        runner.run()
    rig.close()
    assert str(e.value).endswith("Run `labkit demo` again to continue.") and "--resume" not in str(e.value)
    import inspect

    import labkit.demo
    assert "resume_hint=" in inspect.getsource(labkit.demo.run_demo)  # the demo passes its own


def _frames(T, rng):
    """Single-light frames (H, W, 3) of a camera with crosstalk T (columns = lights)."""
    out = {}
    for k, name in enumerate(("red", "green", "blue")):
        lit = np.zeros((32, 32))
        lit[8:24, 8:24] = 2000.0
        f = lit[..., None] * np.asarray(T)[:, k][None, None, :] + rng.normal(0, 3, (32, 32, 3)) + 100
        out[name] = f
    return out


def test_singular_and_ill_conditioned_crosstalk_refused_with_condition_number():
    rng = np.random.default_rng(0)
    good = np.array([[1.0, 0.1, 0.0], [0.12, 1.0, 0.09], [0.0, 0.11, 1.0]])
    ct = estimate_crosstalk(_frames(good, rng), dark=100.0)
    assert ct.condition < 2.0
    same = np.array([[1.0, 1.0, 0.0], [0.9, 0.9, 0.1], [0.0, 0.1, 1.0]])  # red and green seen alike
    with pytest.raises(CalibrationError, match=r"(singular|ill-conditioned) \(condition number [\d.e+]+ > 100\)"):
        estimate_crosstalk(_frames(same, rng), dark=100.0)
    with pytest.raises(CalibrationError, match=r"singular \(condition number"):
        check_conditioning(np.array([[1, 1, 0], [1, 1, 0], [0, 0, 1.0]]))


def test_stored_bad_crosstalk_is_a_clear_error_and_can_be_listed_and_removed(tmp_path):
    s = Session.create(tmp_path / "s.h5")
    s.write_group("calibration/scale", {}, {"mm_per_px": 0.02, "source": "user"})
    s.write_group("calibration/crosstalk", {"matrix": np.array([[1, 1, 0], [1, 1, 0], [0, 0, 1.0]]),
                                            "gains": np.ones(3)}, {"condition": 2e17})
    with pytest.raises(CalibrationError, match=r"calibration/crosstalk: singular \(condition number"):
        crosstalk_with_source(s, "rec_00001")
    names = [c["name"] for c in list_calibrations(s)]
    assert names == ["crosstalk", "scale"]
    r = CliRunner().invoke(cli, ["calibrations", "list", str(s.path), "--json"])
    assert r.exit_code == 0 and '"crosstalk"' in r.output and '"mm_per_px": 0.02' in r.output
    r = CliRunner().invoke(cli, ["calibrations", "remove", str(s.path), "crosstalk"])
    assert r.exit_code == 0, r.output
    assert [c["name"] for c in list_calibrations(s)] == ["scale"]
    assert any(e.get("event") == "calibration_removed" and e["name"] == "crosstalk" for e in s.journal())
    with pytest.raises(SessionError, match=r"no calibration named 'crosstalk' \(stored: scale\)"):
        remove_calibration(s, "crosstalk")
    r = CliRunner().invoke(cli, ["calibrations", "remove", str(s.path), "nope"])
    assert r.exit_code == 1 and "no calibration named 'nope'" in str(r.exception)


def test_rig_home_runs_the_homing_cycle_and_refuses_without_homing(tmp_path):
    """`labkit rig home` clears a homing lock ($22=1 starts in Alarm) on the GRBL simulator through
    pyserial, and on a controller without homing says so in one line."""
    import simulators

    def rig(name, settings):
        simulators.put("grbl", name, simulators.make("grbl", settings=settings))
        simulators.put("pulsegen", name, simulators.make("pulsegen"))
        p = tmp_path / f"{name}.yaml"
        p.write_text(yaml.safe_dump({"name": name, "dispenser": {"port": f"sim://grbl/{name}", "timeout_s": 0.5,
                                                                 "syringe": {"push_direction": "-Z"}},
                                     "leds": {"port": f"sim://pulsegen/{name}", "timeout_s": 0.5}}))
        return p

    try:
        r = CliRunner().invoke(cli, ["rig", "home", str(rig("home-on", {22: 1})), "--yes"])
        assert r.exit_code == 0, r.output
        assert "dispenser homed (needs homing -> Idle)" in r.output
        r = CliRunner().invoke(cli, ["rig", "home", str(rig("home-off", {22: 0})), "--yes"])
        assert r.exit_code == 1 and "homing is disabled on the controller ($22=0)" in str(r.exception)
        r = CliRunner().invoke(cli, ["rig", "home", str(rig("home-ask", {22: 1}))], input=None)
        assert r.exit_code == 1 and "pass --yes" in str(r.exception)
    finally:
        for n in ("home-on", "home-off", "home-ask"):
            simulators.forget("grbl", n)
            simulators.forget("pulsegen", n)
