"""Protocol schema, runner, journal/resume and fault handling on the simulated rig."""

import textwrap
import time

import pytest
import yaml

from labkit import capture
from labkit.config import load_rig
from labkit.errors import ConfigError, LabkitError, SafetyLimitError
from labkit.hardware.rig import open_rig
from labkit.io.session import Session
from labkit.protocol.runner import Runner, expand
from labkit.protocol.schema import load_protocol

FAULT_KINDS = ["no_reply", "garbage", "lost_terminator", "disconnect", "alarm", "stall", "slow"]


def _rig_file(tmp_path, **sim):
    data = {
        "name": "test rig", "simulated": True,
        "dispenser": {"timeout_s": 0.4, "drop": {"step_ul": 1.6, "rate_ul_s": 20.0, "max_ul": 15}},
        "camera": {"export_folder": "exports", "width": 48, "height": 40, "mm_per_px": 0.1, "settle_s": 0.0,
                   "export_timeout_s": 10},
        "simulation": {"camera_mode": "fast", "frames": 12, "pre_trigger_frames": 6, **sim},
    }
    p = tmp_path / "rig.yaml"
    p.write_text(yaml.safe_dump(data))
    return p


def _protocol(tmp_path, text):
    p = tmp_path / "proto.yaml"
    p.write_text(textwrap.dedent(text))
    return load_protocol(p)


def _runner(tmp_path, proto, resume=False, session=None, rig_file=None):
    rig = open_rig(load_rig(rig_file or _rig_file(tmp_path)))
    rig.dispenser.stall_s = 0.3
    rig.simulation.grbl.settings[122] = "1000.000"  # a brisk plunger keeps the test short
    s = session or Session.create(tmp_path / "s.h5", exist_ok=True)
    return Runner(proto, rig, s, resume=resume, confirm=lambda m: None, log=lambda m: None), rig, s


def test_schema_errors_name_the_path(tmp_path):
    p = tmp_path / "bad.yaml"
    p.write_text("name: x\nsteps:\n  - prompt: {message: hi}\n  - drop_series: {drops: 0}\n")
    with pytest.raises(ConfigError, match=r"bad\.yaml: steps\[1\]\.drop_series\.drops: Input should be greater than 0"):
        load_protocol(p)
    p.write_text("name: x\nsteps:\n  - {prompt: {message: a}, prime: {volume_ul: 1}}\n")
    with pytest.raises(ConfigError, match=r"steps\[0\]: Value error, each step needs exactly one"):
        load_protocol(p)
    p.write_text("steps: [\n")
    with pytest.raises(ConfigError, match="not valid YAML"):
        load_protocol(p)
    r = tmp_path / "rig.yaml"
    r.write_text("leds:\n  channels:\n    red: {channel: 1, width_us: 80, max_width_us: 50}\n")
    with pytest.raises(ConfigError, match=r"rig\.yaml: leds: Value error, channels\.red: width_us 80"):
        load_rig(r)


def test_examples_validate():
    from pathlib import Path

    root = Path(__file__).parent.parent / "protocols"
    load_rig(root / "rig_simulated.yaml")
    # what each example says it does (see the comment at its top), unit by unit
    expected = {"drop_series.yaml": ["prompt", "prime"] + ["drop"] * 5,
                "crosstalk.yaml": ["prompt"] + ["light"] * 4,  # red, green, blue alone, then all
                "orientation_campaign.yaml": ["prime"] + (["prompt"] + ["drop"] * 2 * 3) * 2 * 3}
    for name, kinds in expected.items():
        assert [u.kind for u in expand(load_protocol(root / name))] == kinds, name


def test_campaign_expansion_ids():
    from labkit.protocol.schema import Protocol

    proto = Protocol.model_validate({"steps": [{"campaign": {"substrates": ["PLA", "PDMS"], "alphas_deg": [0, 45, 90],
                                                             "repetitions": 2, "drops": 3}}]})
    units = expand(proto)
    drops = [u for u in units if u.kind == "drop"]
    assert len(drops) == 2 * 3 * 2 * 3 and len(units) - len(drops) == 6  # one mount prompt per (substrate, alpha)
    assert drops[4].id == "steps[0].campaign.PLA.alpha0.rep1.drop1"
    assert len({u.id for u in units}) == len(units)


def test_led_limits_refuse_the_protocol(tmp_path):
    proto = _protocol(tmp_path, """
        steps:
          - drop_series: {drops: 1, leds: {red: {width_us: 70}}}
    """)
    runner, rig, s = _runner(tmp_path, proto)
    with pytest.raises(SafetyLimitError, match=r"steps\[0\]\.drop_series\.drop0: LED red: pulse width 70\.00 us"):
        runner.run()
    assert rig.simulation.grbl.rx_log == []  # nothing was sent to the dispenser
    rig.close()


@pytest.mark.parametrize("repetitions, drops", [pytest.param(1, 2, id="18 drops"),
                                                 pytest.param(3, 4, id="108 drops", marks=pytest.mark.slow)])
def test_simulated_campaign(tmp_path, repetitions, drops):
    """Every substrate x azimuth group, its repetitions and drops recorded and registered (the
    full 108-drop campaign, 70 s, runs with -m slow)."""
    proto = _protocol(tmp_path, f"""
        name: big campaign
        steps:
          - campaign: {{substrates: [SiOx, PLA, PDMS], alphas_deg: [0, 45, 90], repetitions: {repetitions}, drops: {drops}}}
    """)
    n = 9 * repetitions * drops
    runner, rig, s = _runner(tmp_path, proto)
    rep = runner.run()
    rig.close()
    recs = s.recordings()
    assert rep.done == n + 9 and len(recs) == n
    assert len(capture.find_headers(rig.export_folder)) == n  # every export registered
    assert {(r["substrate"], r["alpha_deg"]) for r in recs} == {(a, b) for a in ("SiOx", "PLA", "PDMS") for b in (0, 45, 90)}
    assert sorted(r["drop_index"] for r in recs if r["substrate"] == "PDMS") == list(range(n // 3))
    assert not rig.simulation.pulsegen.running  # LEDs off at the end
    assert rig.simulation.grbl.syringe.drops == n


@pytest.mark.parametrize("fault", FAULT_KINDS)
def test_fault_stops_motion_leds_off_and_keeps_drops(tmp_path, fault):
    proto = _protocol(tmp_path, """
        name: faulty
        steps:
          - drop_series: {drops: 6}
    """)
    runner, rig, s = _runner(tmp_path, proto)
    sim = rig.simulation
    real_progress = runner.progress

    def inject(k, n, uid):
        if k == 3:  # three drops done, then the dispenser misbehaves
            sim.grbl.faults.add(fault)
            sim.grbl.slow_s = 2.0
    runner.progress = inject
    if fault == "slow":
        rig.dispenser.link.timeout_s = 0.4
    # the message must be true; a controller that answers nothing (or only noise) cannot
    # confirm its stop (the simulator's state below shows it did stop)
    expect = ("Motion stop NOT confirmed, LEDs off" if fault in ("no_reply", "garbage")
              else "Motion stopped, LEDs off")
    with pytest.raises(LabkitError, match=expect):
        runner.run()
    del real_progress
    sim.grbl.faults.clear()
    time.sleep(0.1)
    sim.grbl.advance()
    # motion stopped
    z = sim.grbl.pos[2]
    time.sleep(0.2)
    sim.grbl.advance()
    assert sim.grbl.pos[2] == pytest.approx(z) and not sim.grbl.queue
    # LEDs off
    assert not sim.pulsegen.running and all(ch["STAT"] == "0" for ch in sim.pulsegen.ch.values())
    # journal intact: three drops done, then the fault
    j = s.journal()
    done = [e["unit"] for e in j if e["event"] == "unit_done"]
    assert done[:3] == [f"steps[0].drop_series.drop{k}" for k in range(3)]
    assert j[-1]["event"] == "fault"
    # no recorded drop lost: every complete export is registered
    sim.camera.wait()
    on_disk = [h for h in capture.find_headers(rig.export_folder) if capture.export_state(h)[0]]
    registered = {r["header_path_abs"] for r in s.recordings()}
    assert {str(h.resolve()) for h in on_disk} <= registered
    rig.close()


def test_resume_does_not_repeat_drops(tmp_path):
    proto = _protocol(tmp_path, """
        name: resumable
        steps:
          - drop_series: {drops: 5}
    """)
    runner, rig, s = _runner(tmp_path, proto)

    def interrupt(k, n, uid):
        if k == 2:
            raise KeyboardInterrupt
    runner.progress = interrupt
    with pytest.raises(LabkitError, match="interrupted \\(Ctrl-C\\)"):
        runner.run()
    rig.close()
    assert len(s.recordings()) == 2
    with pytest.raises(LabkitError, match="already ran in this session"):
        _runner(tmp_path, proto, session=s)[0].run()
    runner2, rig2, _ = _runner(tmp_path, proto, resume=True, session=s)
    rep = runner2.run()
    rig2.close()
    assert rep.skipped == 2 and rep.done == 3
    steps = sorted(r["protocol_step"] for r in s.recordings())
    assert steps == [f"steps[0].drop_series.drop{k}" for k in range(5)]


def test_crosstalk_protocol_records_each_light(tmp_path):
    proto = _protocol(tmp_path, """
        name: ct
        steps:
          - crosstalk: {frames: 3}
    """)
    runner, rig, s = _runner(tmp_path, proto)
    runner.run()
    rig.close()
    lights = [r["extra"].get("light") for r in s.recordings()]
    assert lights == ["red", "green", "blue", "all"]


def test_cli_run_and_rig_check(tmp_path):
    from click.testing import CliRunner

    from labkit.cli import cli

    rig = _rig_file(tmp_path)
    proto = tmp_path / "p.yaml"
    proto.write_text("name: cli run\nsteps:\n  - drop_series: {drops: 2}\n")
    r = CliRunner().invoke(cli, ["rig", "check", str(rig), "--json"])
    assert r.exit_code == 0, r.output
    assert '"firmware": "[VER:1.1h.20190830:]"' in r.output
    r = CliRunner().invoke(cli, ["run", str(proto), "--rig", str(rig), "--dry-run"])
    assert r.exit_code == 0 and "no device touched" in r.output
    r = CliRunner().invoke(cli, ["run", str(proto), "--rig", str(rig), "--yes", "--session", str(tmp_path / "c.h5")])
    assert r.exit_code == 0, r.output
    assert len(Session(tmp_path / "c.h5").recordings()) == 2


def test_a_bug_is_reraised_as_itself_after_the_safe_stop(tmp_path):
    """Only expected faults become one line; anything else is the bug it is (hardware first)."""
    proto = _protocol(tmp_path, """
        name: buggy
        steps:
          - drop_series: {drops: 3}
    """)
    runner, rig, s = _runner(tmp_path, proto)

    def bug(k, n, uid):
        if k == 1:
            raise ZeroDivisionError("a bug in a callback")
    runner.progress = bug
    with pytest.raises(ZeroDivisionError, match="a bug in a callback"):
        runner.run()
    sim = rig.simulation
    assert not sim.pulsegen.running and all(ch["STAT"] == "0" for ch in sim.pulsegen.ch.values())
    assert not sim.grbl.queue
    fault = s.journal()[-1]
    assert fault["event"] == "fault" and fault["message"].startswith("internal error ZeroDivisionError")
    assert fault["motion_stopped"] and fault["leds_off"]
    rig.close()


def test_syringe_capacity_comes_from_the_syringe_config(tmp_path):
    from labkit.hardware.grbl import SyringeConfig

    proto = _protocol(tmp_path, """
        name: too many
        steps:
          - drop_series: {drops: 300}
    """)
    runner, rig, s = _runner(tmp_path, proto)
    cap = SyringeConfig(4.61, 60.0).capacity_ul
    with pytest.raises(SafetyLimitError, match=f"the syringe holds {cap:.0f} uL"):
        runner.check_limits()
    rig.close()


def test_rates_the_dispenser_cannot_run_are_refused_before_anything_moves(tmp_path):
    """GRBL never moves slower than 1 mm/min: 0.278 uL/s of a 4.61 mm bore. A slower prime, or
    drops at a slower rate, are refused by the plan with the minimum named, not run faster."""
    from labkit.protocol.plan import plan

    rig = open_rig(load_rig(_rig_file(tmp_path)))
    slow = _protocol(tmp_path, "name: slow\nsteps:\n  - prime: {volume_ul: 1, rate_ul_s: 0.05}\n")
    with pytest.raises(SafetyLimitError, match=r"prime.*flow 0\.05 uL/s is below GRBL's minimum feed of 1 mm/min "
                                               r"= 0\.2782 uL/s"):
        plan(slow, rig)
    f = _rig_file(tmp_path)
    data = yaml.safe_load(f.read_text())
    data["dispenser"]["drop"]["rate_ul_s"] = 0.1
    f.write_text(yaml.safe_dump(data))
    drops = _protocol(tmp_path, "name: d\nsteps:\n  - drop_series: {drops: 1}\n")
    with pytest.raises(SafetyLimitError, match=r"drops \(the rig file's dispenser.drop.rate_ul_s\): flow 0\.1 uL/s "
                                               r"is below"):
        plan(drops, open_rig(load_rig(f)))
    ok = _protocol(tmp_path, "name: ok\nsteps:\n  - prime: {volume_ul: 1, rate_ul_s: 0.5}\n")
    assert [u.kind for u in plan(ok, rig)] == ["prime"]
