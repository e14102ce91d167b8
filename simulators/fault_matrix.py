"""The rig's fault matrix: every fault kind x every serial device of the simulated rig, and the
camera's own faults, each followed by `--resume` (used by tests/test_rig_faults.py and benchmarks/rig_faults.py).

One case: a 3-drop protocol runs on a fresh simulated rig; after 1 drop the fault is injected
into one device; the run must stop with one clear line; then (fault cleared, as an operator
would fix it) a resumed run completes. Measured: motion stopped and LEDs off in the simulators'
own state, what the message claims, and that each drop ends with exactly one recording with its
own label.
"""

from __future__ import annotations

import time
from pathlib import Path

import yaml

from labkit.config import load_rig
from labkit.errors import LabkitError
from labkit.hardware.rig import open_rig
from labkit.io.session import Session
from labkit.protocol.runner import Runner
from labkit.protocol.schema import load_protocol

FAULTS = ["no_reply", "garbage", "lost_terminator", "disconnect", "alarm", "stall", "slow"]
DEVICES = ["dispenser", "leds"]
# The camera has no serial link: of the fault kinds only these apply to it (no export after the
# trigger; a broken export in the folder). Its "slow" (a late export) is covered by the runner's
# export timeout and is not a fault until that runs out.
CAMERA_FAULTS = ["no_reply", "garbage"]
CASES = [(d, f) for d in DEVICES for f in FAULTS] + [("camera", f) for f in CAMERA_FAULTS]
DROPS = 3


def _files(folder: Path) -> tuple[Path, Path]:
    rig = {"name": "fault matrix rig", "simulated": True,
           "dispenser": {"timeout_s": 0.4, "drop": {"step_ul": 1.6, "rate_ul_s": 20.0, "max_ul": 15}},
           "leds": {"timeout_s": 0.4},
           "camera": {"export_folder": "exports", "width": 48, "height": 40, "mm_per_px": 0.1, "settle_s": 0.0,
                      "export_timeout_s": 4},
           "simulation": {"camera_mode": "fast", "frames": 12, "pre_trigger_frames": 6}}
    (folder / "rig.yaml").write_text(yaml.safe_dump(rig))
    (folder / "proto.yaml").write_text(f"name: fault matrix\nsteps:\n  - drop_series: {{drops: {DROPS}}}\n")
    return folder / "rig.yaml", folder / "proto.yaml"


def _runner(rig_file, proto_file, session, resume):
    rig = open_rig(load_rig(rig_file))
    rig.dispenser.stall_s = 0.3
    rig.simulation.grbl.settings[122] = "1000.000"  # a brisk plunger keeps the case short
    rig.simulation.pulsegen.stall_s = 1.5
    return Runner(load_protocol(proto_file), rig, session, resume=resume, confirm=lambda m: None,
                  log=lambda m: None), rig


def run_case(folder: str | Path, device: str, fault: str) -> dict:
    """Run one case in an empty `folder`; returns its measurements (see the module docstring)."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    rig_file, proto_file = _files(folder)
    session = Session.create(folder / "s.h5")
    t0 = time.monotonic()
    runner, rig = _runner(rig_file, proto_file, session, resume=False)
    sim = rig.simulation
    target = {"dispenser": sim.grbl, "leds": sim.pulsegen, "camera": sim.camera}[device]

    def inject(k, n, uid):
        if k == 1:
            target.faults.add(fault)
            if device != "camera":
                target.slow_s = 2.0
    runner.progress = inject
    message, stopped_by = "", ""
    try:
        runner.run()
        stopped_by = "completed (fault had no effect)"
    except LabkitError as exc:
        message = str(exc)
        stopped_by = "LabkitError"
    t_fault = time.monotonic() - t0
    target.faults.clear()
    time.sleep(0.05)
    sim.grbl.advance()
    z = sim.grbl.pos[2]
    time.sleep(0.15)
    sim.grbl.advance()
    motion_stopped = sim.grbl.pos[2] == z and not sim.grbl.queue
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
    want = [f"steps[0].drop_series.drop{k}" for k in range(DROPS)]
    labels_ok = all(r["drop_index"] == int(r["protocol_step"].rsplit("drop", 1)[1]) for r in session.recordings())
    return {
        "device": device, "fault": fault, "stopped_by": stopped_by, "message": message,
        "one_line": bool(message) and "\n" not in message,
        "motion_stopped": motion_stopped, "leds_off": leds_off,
        "message_true": (claims_motion <= motion_stopped) and (claims_leds <= leds_off),
        "claims_motion_stopped": claims_motion, "claims_leds_off": claims_leds,
        "recordings_before_resume": done_before, "resume_error": resume_error,
        "each_drop_once": sorted(steps) == want, "labels_ok": labels_ok,
        "seconds_to_stop": round(t_fault, 2), "seconds_total": round(time.monotonic() - t0, 2),
    }
