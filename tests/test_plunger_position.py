"""The plunger position across faults and processes: journaled by the runner after every move and
every stop, restored on resume in a new runner and rig, re-read from the controller's MPos after a
stall, and the syringe check on resume counting what is left rather than a full syringe (unless
the operator says it was refilled)."""

import threading
import time

import pytest
import yaml

import simulators
from labkit.config import load_rig
from labkit.errors import LabkitError, SafetyLimitError
from labkit.hardware.grbl import GrblDispenser, SyringeConfig
from labkit.hardware.rig import open_rig
from labkit.hardware.serial_link import SerialLink
from labkit.io.session import Session
from labkit.protocol.runner import Runner
from labkit.protocol.schema import load_protocol


def _rig_file(tmp_path, travel_mm=60.0):
    data = {"name": "plunger rig", "simulated": True,
            "dispenser": {"timeout_s": 0.4, "drop": {"step_ul": 1.6, "rate_ul_s": 20.0, "max_ul": 15},
                          "syringe": {"travel_mm": travel_mm}},
            "camera": {"export_folder": "exports", "width": 48, "height": 40, "mm_per_px": 0.1, "settle_s": 0.0,
                       "export_timeout_s": 10},
            "simulation": {"camera_mode": "fast", "frames": 12, "pre_trigger_frames": 6}}
    p = tmp_path / "rig.yaml"
    p.write_text(yaml.safe_dump(data))
    return p


def _runner(tmp_path, proto_text, session, resume=False, travel_mm=60.0):
    proto = tmp_path / "proto.yaml"
    proto.write_text(proto_text)
    rig = open_rig(load_rig(_rig_file(tmp_path, travel_mm)))
    rig.dispenser.stall_s = 0.3
    rig.simulation.grbl.settings[122] = "1000.000"
    return Runner(load_protocol(proto), rig, session, resume=resume, confirm=lambda m: None,
                  log=lambda m: None), rig


def _records(session):
    return [e for e in session.journal() if isinstance(e.get("plunger"), dict)]


def _mpos_travel(rig):
    """Plunger travel used (mm) as the simulated controller's MPos says, from the driver's origin."""
    d = rig.dispenser
    return (rig.simulation.grbl.pos[2] - d.origin_z_mm) * d.push_sign


DROPS = "name: plunger\nsteps:\n  - drop_series: {drops: 5}\n"


def test_position_is_journaled_and_restored_in_a_new_rig_on_resume(tmp_path):
    s = Session.create(tmp_path / "s.h5")
    runner, rig = _runner(tmp_path, DROPS, s)

    def interrupt(k, n, uid):
        if k == 3:
            raise KeyboardInterrupt
    runner.progress = interrupt
    with pytest.raises(LabkitError, match="interrupted"):
        runner.run()
    used_mm = rig.dispenser.position_mm
    assert used_mm > 0 and used_mm == pytest.approx(_mpos_travel(rig), abs=1e-9)
    recs = _records(s)
    done = [e for e in recs if e["event"] == "unit_done"]
    assert len(done) == 3 and all(e["plunger"]["position_mm"] > 0 for e in done)
    assert [e["plunger"]["position_mm"] for e in done] == sorted(e["plunger"]["position_mm"] for e in done)
    before = [e for e in recs if e["event"] == "plunger"]  # before each move: the most it may push
    assert len(before) == 3 and all(e["plunger"]["pending_mm"] > 0 for e in before)
    assert recs[-1]["event"] == "fault" and recs[-1]["plunger"]["position_mm"] == pytest.approx(used_mm)
    rig.close()

    # the next process, another controller power cycle (a fresh simulator: MPos 0): the stored
    # travel is kept, and the driver's own check refuses more than is left
    runner2, rig2 = _runner(tmp_path, DROPS, s, resume=True)
    seen = {}

    def look(rig):
        def progress(k, n, uid):  # at the first unit of the resumed run, after connecting
            if "pos" not in seen:
                d = rig.dispenser
                seen["pos"] = d.position_mm
                left_ul = (d.syringe.travel_mm - d.position_mm) * d.syringe.ul_per_mm
                with pytest.raises(SafetyLimitError, match=rf"only {left_ul:.1f} uL .* are left; refill"):
                    d.dispense(left_ul + 1.0, 10.0)
        return progress
    runner2.progress = look(rig2)
    rep = runner2.run()
    assert rep.done == 2 and rep.skipped == 3
    assert seen["pos"] == pytest.approx(used_mm)  # not 0: the session's record
    assert rig2.dispenser.position_mm > used_mm
    restored = [e for e in s.journal() if e.get("event") == "plunger" and e.get("restored")]
    assert len(restored) == 1 and restored[0]["plunger"]["position_mm"] == pytest.approx(used_mm)
    final = rig2.dispenser.position_mm
    rig2.close()

    # the same controller kept its MPos (no power cycle): the position is re-read from it
    s2 = Session.create(tmp_path / "s2.h5")
    runner3, rig3 = _runner(tmp_path, DROPS, s2)
    runner3.progress = interrupt
    with pytest.raises(LabkitError, match="interrupted"):
        runner3.run()
    mpos = rig3.simulation.grbl.pos
    rig3.close()
    runner4, rig4 = _runner(tmp_path, DROPS, s2, resume=True)
    rig4.simulation.grbl.pos = mpos
    runner4.progress = look(rig4)
    seen.clear()
    runner4.run()
    assert seen["pos"] == pytest.approx(mpos[2], abs=1e-9)
    assert [e["plunger"]["position_mm"] for e in s2.journal() if e.get("restored")] == [pytest.approx(mpos[2])]
    rig4.close()
    # the resumed run counted on from the record: stored travel + what the new controller moved
    assert final == pytest.approx(used_mm + rig2.simulation.grbl.pos[2], abs=1e-9)


def test_stall_mid_move_resyncs_from_mpos_and_resume_refuses_what_is_not_left(tmp_path):
    """A prime stalls halfway: position_mm is what the controller reports; the prime is redone on
    resume, and with the travel it already used the rest no longer fits the syringe."""
    proto = "name: stalled prime\nsteps:\n  - prime: {volume_ul: 30, rate_ul_s: 10}\n  - drop_series: {drops: 3}\n"
    travel = 3.0  # 3 mm of a 4.61 mm bore: 50 uL; the protocol needs about 30 + 3 x 5 = 45 uL
    s = Session.create(tmp_path / "s.h5")
    runner, rig = _runner(tmp_path, proto, s, travel_mm=travel)
    grbl = rig.simulation.grbl

    def stall_soon(k, n, uid):
        if k == 0:
            threading.Thread(target=lambda: (time.sleep(0.6), grbl.faults.add("stall")), daemon=True).start()
    runner.progress = stall_soon
    with pytest.raises(LabkitError, match="stalled"):
        runner.run()
    grbl.faults.clear()
    d = rig.dispenser
    assert 0 < d.position_mm * d.syringe.ul_per_mm < 30  # cut short
    assert d.position_mm == pytest.approx(_mpos_travel(rig), abs=1e-9)  # the controller's word, to the step
    fault = _records(s)[-1]
    assert fault["event"] == "fault" and fault["plunger"]["position_mm"] == pytest.approx(d.position_mm)
    used_ul = d.position_mm * d.syringe.ul_per_mm
    rig.close()

    runner2, rig2 = _runner(tmp_path, proto, s, resume=True, travel_mm=travel)
    with pytest.raises(SafetyLimitError) as e:
        runner2.run()
    msg = str(e.value)
    cap = travel * rig2.dispenser.syringe.ul_per_mm
    assert "remaining unit(s) need about 45 uL" in msg
    assert f"only {cap - used_ul:.1f} uL of the syringe's {cap:.0f} uL are left ({used_ul:.1f} uL used" in msg
    assert "\n" not in msg and "nothing was moved" in msg
    assert not rig2.connected and not [e for e in rig2.dispenser.link.log if e.direction == "TX"]  # nothing sent
    starts = [e for e in s.journal() if e.get("event") == "run_start"]
    assert len(starts) == 1  # the refused resume journaled nothing
    rig2.close()

    assert "labkit run --resume --refilled" in msg

    # the operator refills: the resumed run counts from a full syringe and completes
    runner3, rig3 = _runner(tmp_path, proto, s, resume=True, travel_mm=travel)
    runner3.refilled = True
    rep = runner3.run()
    assert rep.done == 4 and rep.skipped == 0
    refill = [e for e in s.journal() if e.get("refilled")]
    assert len(refill) == 1 and refill[0]["plunger"]["position_mm"] == 0
    assert rig3.dispenser.position_mm == pytest.approx(rig3.simulation.grbl.pos[2], abs=1e-9)
    rig3.close()
    assert sorted(r["protocol_step"] for r in s.recordings()) == [f"steps[1].drop_series.drop{k}" for k in range(3)]


def test_restored_position_counts_a_move_cut_off_by_a_killed_process():
    """A record taken before a move (`pending_mm`: the most it may push): with the controller's
    MPos lost the pending travel counts as used; with MPos kept, MPos decides."""
    sim = simulators.instance("grbl", "plunger-pending", set())
    sim.clear_output()
    d = GrblDispenser(SerialLink("sim://grbl/plunger-pending", "dispenser", timeout_s=0.5), SyringeConfig())
    d.restore_plunger({"position_mm": 2.0, "origin_z_mm": 0.0, "pending_mm": 0.9})
    d.connect()  # MPos 0 < the stored 2 mm: a power cycle
    assert d.position_mm == pytest.approx(2.9)
    d.close()
    sim.pos = (0.0, 0.0, 2.4)  # the move ran 0.4 mm before the process died, the controller kept it
    d = GrblDispenser(SerialLink("sim://grbl/plunger-pending", "dispenser", timeout_s=0.5), SyringeConfig())
    d.restore_plunger({"position_mm": 2.0, "origin_z_mm": 0.0, "pending_mm": 0.9})
    d.connect()
    assert d.position_mm == pytest.approx(2.4)
    d.close()
    simulators.forget("grbl", "plunger-pending")
