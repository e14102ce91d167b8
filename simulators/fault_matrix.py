"""The rig's fault matrix: every fault kind x every serial device of the simulated rig (the GRBL
dispenser, the pulse generator and, as a second dispenser, the NE-1000 pump), the camera's own
faults, and four scenarios, each followed by `--resume` (used by tests/test_rig_faults.py and
benchmarks/rig_faults.py).

One case: a 3-drop protocol runs on a fresh simulated rig; after 1 drop the fault is injected
into one device; the run must stop with one clear line; then (fault cleared, as an operator
would fix it) a resumed run completes. Measured: motion stopped and LEDs off in the simulators'
own state, what the message claims, and that each drop ends with exactly one recording with its
own label.

The scenarios (`SCENARIOS`), each injected after the first drop like a fault:

- dispenser/alarm2_late_reset: the GRBL controller's soft limits come on ($20=1 behind the
  driver's back), so the next move raises ALARM:2, and the firmware's report_alarm_message delay
  is stretched to 3 s (a loaded controller): the driver's first reset falls inside that window
  and is discarded; a later one must bring the controller back;
- dispenser/long_prime: the protocol primes 4 uL at 1 uL/s (about 4 s, ten link timeouts)
  between the first drop and the other two; Ctrl-C arrives 1 s into the prime;
- dispenser/garbled_status: one status report arrives garbled (line noise: a doubled decimal
  point); the driver polls again, so the run is expected to complete unharmed (`expect_stop`
  False), and the resume has nothing left to do;
- operator/closed_stdin: the protocol asks the operator (a refill prompt) between the first
  drop and the other two, and the terminal's stdin closes after the first drop (a dropped SSH
  session); the resumed run confirms its prompts (`--yes`).
"""

from __future__ import annotations

import _thread
import io
import sys
import threading
import time
from pathlib import Path

import yaml

from labkit.config import load_rig
from labkit.errors import LabkitError
from labkit.hardware.rig import open_rig
from labkit.io.session import Session
from labkit.protocol import runner as runner_module
from labkit.protocol.runner import Runner, expand
from labkit.protocol.schema import load_protocol

FAULTS = ["no_reply", "garbage", "lost_terminator", "disconnect", "alarm", "stall", "slow"]
DEVICES = ["dispenser", "leds"]
# The camera has no serial link: of the fault kinds only these apply to it (no export after the
# trigger; a broken export in the folder). Its "slow" (a late export) is covered by the runner's
# export timeout and is not a fault until that runs out.
CAMERA_FAULTS = ["no_reply", "garbage"]
# The NE-1000 pump as the dispenser: its simulator has no limit switch, so "alarm" (a hard-limit
# alarm) does not apply; a pump alarm (A?S, stalled) is its "stall".
PUMP_FAULTS = ["no_reply", "garbage", "lost_terminator", "disconnect", "stall", "slow"]
SCENARIOS = [("dispenser", "alarm2_late_reset"), ("dispenser", "long_prime"), ("dispenser", "garbled_status"),
             ("operator", "closed_stdin")]
CASES = ([(d, f) for d in DEVICES for f in FAULTS] + [("camera", f) for f in CAMERA_FAULTS]
         + [("pump", f) for f in PUMP_FAULTS] + SCENARIOS)
DROPS = 3
#: scenarios after which the run is expected to go on (the fault is one the driver recovers from)
NO_STOP = {"garbled_status"}
PRIME_UL, PRIME_RATE_UL_S, PRIME_INTERRUPT_S = 4.0, 1.0, 1.0
STRETCHED_ALARM_WINDOW_S = 3.0


def _protocol_text(fault: str) -> str:
    """The case's protocol: 3 drops; the long prime or the operator's prompt after the first."""
    if fault == "long_prime":
        middle = f"  - prime: {{volume_ul: {PRIME_UL:g}, rate_ul_s: {PRIME_RATE_UL_S:g}}}\n"
    elif fault == "closed_stdin":
        middle = "  - prompt: {message: Refill the syringe}\n"
    else:
        return f"name: fault matrix\nsteps:\n  - drop_series: {{drops: {DROPS}}}\n"
    return (f"name: fault matrix\nsteps:\n  - drop_series: {{drops: 1}}\n{middle}"
            f"  - drop_series: {{drops: {DROPS - 1}, substrate: SiOx}}\n")


def _files(folder: Path, device: str = "dispenser", fault: str = "") -> tuple[Path, Path]:
    backend = "ne1000" if device == "pump" else "grbl"
    rig = {"name": "fault matrix rig", "simulated": True,
           "dispenser": {"backend": backend, "timeout_s": 0.4,
                         "drop": {"step_ul": 1.6, "rate_ul_s": 20.0, "max_ul": 15}},
           "leds": {"timeout_s": 0.4},
           "camera": {"export_folder": "exports", "width": 48, "height": 40, "mm_per_px": 0.1, "settle_s": 0.0,
                      "export_timeout_s": 4},
           "simulation": {"camera_mode": "fast", "frames": 12, "pre_trigger_frames": 6}}
    (folder / "rig.yaml").write_text(yaml.safe_dump(rig))
    (folder / "proto.yaml").write_text(_protocol_text(fault))
    return folder / "rig.yaml", folder / "proto.yaml"


def _runner(rig_file, proto_file, session, resume, confirm="auto"):
    """A runner on a fresh simulated rig; `confirm` "auto" answers every prompt (--yes), None
    asks the terminal (labkit run without --yes)."""
    rig = open_rig(load_rig(rig_file))
    if rig.simulation.grbl is not None:
        rig.dispenser.stall_s = 0.3
        rig.simulation.grbl.settings[122] = "1000.000"  # a brisk plunger keeps the case short
    rig.simulation.pulsegen.stall_s = 1.5
    return Runner(load_protocol(proto_file), rig, session, resume=resume,
                  confirm=(lambda m: None) if confirm == "auto" else confirm, log=lambda m: None), rig


def _dispenser_idle(sim) -> bool:
    """The simulated dispenser is not moving: GRBL's position unchanged over 0.15 s with nothing
    queued, or the NE-1000 not pumping and its volume unchanged."""
    if sim.grbl is not None:
        sim.grbl.advance()
        z = sim.grbl.pos[2]
        time.sleep(0.15)
        sim.grbl.advance()
        return sim.grbl.pos[2] == z and not sim.grbl.queue
    pump = sim.ne1000
    pump.advance()
    v = pump.infused_ul
    time.sleep(0.15)
    pump.advance()
    return pump.running_since is None and pump.infused_ul == v


def run_case(folder: str | Path, device: str, fault: str) -> dict:
    """Run one case in an empty `folder`; returns its measurements (see the module docstring)."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    rig_file, proto_file = _files(folder, device, fault)
    session = Session.create(folder / "s.h5")
    t0 = time.monotonic()
    runner, rig = _runner(rig_file, proto_file, session, resume=False,
                          confirm=None if fault == "closed_stdin" else "auto")
    sim = rig.simulation
    target = {"dispenser": sim.grbl, "pump": sim.ne1000, "leds": sim.pulsegen, "camera": sim.camera,
              "operator": None}[device]
    injected = {"done": fault in FAULTS, "timer": None}
    saved_stdin, saved_terminal = sys.stdin, runner_module.stdin_is_terminal

    def interrupt_prime():
        # the prime is still moving: Ctrl-C now, and again every 0.3 s while it moves, as an
        # operator presses it again (a KeyboardInterrupt raised while the main thread is inside a
        # C call, such as an HDF5 write, can be swallowed there); never once the stop has begun
        if sim.grbl.queue and sim.grbl.state == "Run" and sim.grbl.hold is None and not injected.get("over"):
            injected["done"] = True
            _thread.interrupt_main()
            injected["timer"] = threading.Timer(0.3, interrupt_prime)
            injected["timer"].start()

    def inject(k, n, uid):
        if k != 1:
            return
        if fault in FAULTS:
            target.faults.add(fault)
            if device != "camera":
                target.slow_s = 2.0
        elif fault == "alarm2_late_reset":
            target.settings[20] = "1"  # soft limits on behind the driver's back: the next move alarms
            target.alarm_window_s = STRETCHED_ALARM_WINDOW_S
            injected["done"] = True
        elif fault == "long_prime" and ".prime" in uid and injected["timer"] is None:
            injected["timer"] = threading.Timer(PRIME_INTERRUPT_S, interrupt_prime)
            injected["timer"].start()
        elif fault == "garbled_status":
            target.garble_reports = 1
        elif fault == "closed_stdin":
            closed = io.StringIO()
            closed.close()
            sys.stdin = closed  # the operator's terminal is gone
            injected["done"] = True
    runner.progress = inject
    message, stopped_by = "", ""
    if fault == "closed_stdin":  # the run starts from a terminal
        runner_module.stdin_is_terminal = lambda: True
    try:
        runner.run()
        stopped_by = "completed (fault had no effect)"
    except LabkitError as exc:
        message = str(exc)
        stopped_by = "LabkitError"
    finally:
        injected["over"] = True
        if injected["timer"] is not None:
            injected["timer"].cancel()
        sys.stdin, runner_module.stdin_is_terminal = saved_stdin, saved_terminal
    if fault == "garbled_status":
        injected["done"] = target.garble_reports == 0  # the garbled report was sent
    t_fault = time.monotonic() - t0
    if target is not None and hasattr(target, "faults"):
        target.faults.clear()
    if fault == "alarm2_late_reset":  # the operator turns the soft limits off again
        target.settings[20] = "0"
        target.alarm_window_s = 0.5
    time.sleep(0.05)
    motion_stopped = _dispenser_idle(sim)
    leds_off = not sim.pulsegen.running and all(ch["STAT"] == "0" for ch in sim.pulsegen.ch.values())
    claims_motion = "Motion stopped" in message
    claims_leds = "LEDs off" in message
    done_before = len(session.recordings())
    rig.close()
    runner2, rig2 = _runner(rig_file, proto_file, session, resume=True)
    resume_error = ""
    try:
        runner2.run()
    except LabkitError as exc:
        resume_error = str(exc)
    rig2.close()
    steps = [r["protocol_step"] for r in session.recordings()]
    want = [u.id for u in expand(load_protocol(proto_file)) if u.kind == "drop"]
    labels_ok = all(r["drop_index"] == int(r["protocol_step"].rsplit("drop", 1)[1]) for r in session.recordings())
    expect_stop = fault not in NO_STOP
    return {
        "device": device, "fault": fault, "injected": injected["done"], "expect_stop": expect_stop,
        "stopped_by": stopped_by, "message": message,
        "one_line": (bool(message) and "\n" not in message) if expect_stop else not message,
        "motion_stopped": motion_stopped, "leds_off": leds_off,
        "message_true": (claims_motion <= motion_stopped) and (claims_leds <= leds_off),
        "claims_motion_stopped": claims_motion, "claims_leds_off": claims_leds,
        "recordings_before_resume": done_before, "resume_error": resume_error,
        "each_drop_once": sorted(steps) == sorted(want), "labels_ok": labels_ok,
        "seconds_to_stop": round(t_fault, 2), "seconds_total": round(time.monotonic() - t0, 2),
    }
