"""Operator flows: closed stdin asks for --yes, the demo's own resume hint, singular or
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


# ------------------------------------------------------------------ no terminal, no moves
_COUNTING_CHILD = """
import atexit, json, sys
import simulators.base

fed = []
real_feed = simulators.base.DeviceSim.feed


def feed(self, data):
    fed.append(len(data))
    return real_feed(self, data)


simulators.base.DeviceSim.feed = feed
out = sys.argv[1]
atexit.register(lambda: open(out, "w").write(json.dumps(sum(fed))))
from labkit.cli import main

sys.argv = ["labkit"] + sys.argv[2:]
main()
"""


def _labkit_run(tmp_path, proto, *extra, stdin="devnull"):
    """`labkit run` in a process of its own with no terminal; returns (process, bytes the simulators got)."""
    import json
    import os
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    child = tmp_path / "child.py"
    child.write_text(_COUNTING_CHILD)
    count = tmp_path / "bytes.json"
    env = {**os.environ, "PYTHONPATH": str(root), "OMP_NUM_THREADS": "1", "COLUMNS": "400"}
    kw = {"stdin": subprocess.DEVNULL} if stdin == "devnull" else {"preexec_fn": lambda: os.close(0)}
    p = subprocess.run([sys.executable, str(child), str(count), "run", str(proto), "--rig", str(_rig_file(tmp_path)),
                        "--session", str(tmp_path / "s.h5"), *extra], capture_output=True, text=True, env=env,
                       cwd=tmp_path, timeout=120, **kw)
    return p, json.loads(count.read_text())


@pytest.mark.parametrize("stdin", ["devnull", "closed"])
def test_run_without_a_terminal_is_refused_before_any_byte_when_it_would_prompt(tmp_path, stdin):
    proto = tmp_path / "p.yaml"
    proto.write_text("name: prompted\nsteps:\n  - prompt: {message: Fill the syringe with degassed water}\n"
                     "  - campaign: {substrates: [PDMS], alphas_deg: [0, 45], drops: 1}\n")
    p, sent = _labkit_run(tmp_path, proto, stdin=stdin)
    err = " ".join(p.stderr.split())
    assert p.returncode == 1, p.stderr
    assert "would ask the operator 3 question(s)" in err and "'Fill the syringe with degassed water'" in err
    assert "Mount substrate PDMS with its grooves at alpha = 0 deg" in err and "pass --yes" in err
    assert "Traceback" not in p.stderr and len(p.stderr.strip().splitlines()) == 1
    assert sent == 0  # not one byte to the dispenser or the pulse generator
    assert not (tmp_path / "s.h5").exists()  # no session made, so no run_start journaled
    assert not any((tmp_path / "exports").glob("*"))  # no drop, no export


def test_run_without_a_terminal_and_without_prompts_runs(tmp_path):
    proto = tmp_path / "p.yaml"
    proto.write_text("name: unprompted\nsteps:\n  - drop_series: {drops: 1}\n")
    p, sent = _labkit_run(tmp_path, proto)
    assert p.returncode == 0, p.stderr
    assert sent > 0 and len(Session(tmp_path / "s.h5").recordings()) == 1


def test_runner_without_a_terminal_refuses_before_connecting(tmp_path, monkeypatch):
    """The runner itself (its default confirm is the terminal) checks before the rig is connected."""
    import io

    from labkit.config import load_rig
    from labkit.hardware.rig import open_rig
    from labkit.protocol.runner import Runner
    from labkit.protocol.schema import load_protocol

    proto = tmp_path / "p.yaml"
    proto.write_text("name: prompted\nsteps:\n  - prompt: {message: Mount the substrate}\n"
                     "  - drop_series: {drops: 1}\n")
    monkeypatch.setattr("sys.stdin", io.StringIO(""))
    rig = open_rig(load_rig(_rig_file(tmp_path)))
    s = Session.create(tmp_path / "s.h5")
    with pytest.raises(LabkitError, match=r"1 question\(s\) \('Mount the substrate'\) but stdin is closed"):
        Runner(load_protocol(proto), rig, s, log=lambda m: None).run()
    assert not rig.connected and not [e for e in rig.dispenser.link.log if e.direction == "TX"]
    assert s.journal() == []
    rig.close()


# ------------------------------------------------------------------ resume repeats the block's set-up prompt
def _campaign_runner(tmp_path, session, resume, events):
    from labkit.config import load_rig
    from labkit.hardware.rig import open_rig
    from labkit.protocol.runner import Runner
    from labkit.protocol.schema import load_protocol

    proto = tmp_path / "c.yaml"
    proto.write_text("name: mounts\nsteps:\n  - campaign: {substrates: [SiOx], alphas_deg: [0, 45], drops: 3}\n")
    rig = open_rig(load_rig(_rig_file(tmp_path)))
    rig.dispenser.stall_s = 0.3
    rig.simulation.grbl.settings[122] = "1000.000"

    def confirm(message):
        events.append(("ask", message))

    def progress(k, n, uid):
        events.append(("unit", uid, rig.simulation.substrate, rig.simulation.alpha_deg))
    return Runner(load_protocol(proto), rig, session, resume=resume, confirm=confirm, log=lambda m: None,
                  progress=progress), rig


MOUNT = "Mount substrate SiOx with its grooves at alpha = {:g} deg to the camera axis"
BLOCK = "steps[0].campaign.SiOx.alpha{:g}"


@pytest.mark.parametrize("stop_at,repeated", [(6, 45), (4, None), (1, 0)])
def test_resume_asks_the_set_up_prompt_of_its_block_again(tmp_path, stop_at, repeated):
    """Units: mount@0 (0), three drops (1-3), mount@45 (4), three drops (5-7). Interrupted before
    unit `stop_at`, the resumed run (a new rig: its stage knows nothing) asks the mount prompt of
    that block first if it was answered before, and then sets the stage from it."""
    s = Session.create(tmp_path / "s.h5")
    events = []
    runner, rig = _campaign_runner(tmp_path, s, False, events)
    real = runner.progress

    def interrupt(k, n, uid):
        real(k, n, uid)
        if k == stop_at:
            raise KeyboardInterrupt
    runner.progress = interrupt
    with pytest.raises(LabkitError, match="interrupted"):
        runner.run()
    rig.close()

    events.clear()
    runner2, rig2 = _campaign_runner(tmp_path, s, True, events)
    rig2.simulation.stage("none", -1.0)  # a fresh process: the stage is not where the block needs it
    rep = runner2.run()
    rig2.close()
    asks = [e[1] for e in events if e[0] == "ask"]
    if repeated is None:  # stopped at the block's own prompt: asked once, as a unit of the plan
        assert asks == [MOUNT.format(45)] and rep.repeated == 0
        assert not any(e.get("event") == "prompt_repeated" for e in s.journal())
        return
    assert events[0] == ("ask", MOUNT.format(repeated))  # before the first remaining drop
    assert rep.repeated == 1 and asks.count(MOUNT.format(repeated)) == 1
    first = next(e for e in events if e[0] == "unit")
    assert first[1].startswith(BLOCK.format(repeated)) and first[2:] == ("SiOx", repeated)  # stage set again
    again = [e["unit"] for e in s.journal() if e.get("event") == "prompt_repeated"]
    assert again == [BLOCK.format(repeated) + ".mount"]
    if repeated == 0:
        assert asks == [MOUNT.format(0), MOUNT.format(45)]
    steps = sorted(r["protocol_step"] for r in s.recordings())
    assert steps == sorted(f"{BLOCK.format(a)}.rep0.drop{k}" for a in (0, 45) for k in range(3))
    assert all(r["alpha_deg"] == float(r["protocol_step"].split(".alpha")[1].split(".")[0]) for r in s.recordings())


def test_resume_without_a_terminal_names_the_repeated_prompt(tmp_path, monkeypatch):
    import io

    s = Session.create(tmp_path / "s.h5")
    runner, rig = _campaign_runner(tmp_path, s, False, [])

    def interrupt(k, n, uid):
        if k == 2:
            raise KeyboardInterrupt
    runner.progress = interrupt
    with pytest.raises(LabkitError, match="interrupted"):
        runner.run()
    rig.close()
    runner2, rig2 = _campaign_runner(tmp_path, s, True, [])
    from labkit.protocol.runner import _ask_operator
    runner2.confirm = _ask_operator
    monkeypatch.setattr("sys.stdin", io.StringIO(""))
    n = len(s.journal())
    with pytest.raises(LabkitError, match=r"2 question\(s\) \('Mount substrate SiOx with its grooves at alpha = 0"):
        runner2.run()
    assert not rig2.connected and len(s.journal()) == n
    rig2.close()


def test_cli_resume_without_a_terminal_is_refused_when_the_block_prompt_comes_again(tmp_path):
    """`labkit run --resume` in a process with stdin=DEVNULL: the session's earlier run answered
    the mount prompt of the block it stopped in; asked again now, it cannot be: refused, nothing sent."""
    s = Session.create(tmp_path / "s.h5")
    runner, rig = _campaign_runner(tmp_path, s, False, [])

    def interrupt(k, n, uid):
        if k == 2:
            raise KeyboardInterrupt
    runner.progress = interrupt
    with pytest.raises(LabkitError, match="interrupted"):
        runner.run()
    rig.close()
    n = len(s.journal())
    p, sent = _labkit_run(tmp_path, tmp_path / "c.yaml", "--resume")
    err = " ".join(p.stderr.split())
    assert p.returncode == 1, p.stderr
    assert "would ask the operator 2 question(s)" in err and MOUNT.format(0)[:50] in err and "pass --yes" in err
    assert sent == 0 and len(Session(tmp_path / "s.h5").journal()) == n
