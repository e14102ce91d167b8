"""One device layer (issue 15.1): every backend implements labkit.hardware.devices' protocols, the
runner stores each device's read() with every drop, labkit itself never imports simulators, and
the NE-1000 backend does all a protocol asks, its stop() raising when the pump did not stop."""

import subprocess
import sys
from pathlib import Path

import pytest
import yaml

import simulators
from labkit.config import load_rig
from labkit.errors import DeviceError
from labkit.hardware import devices
from labkit.hardware.ne1000 import NE1000Pump
from labkit.hardware.rig import open_rig
from labkit.hardware.serial_link import SerialLink
from labkit.io.session import Session
from labkit.protocol.runner import Runner
from labkit.protocol.schema import load_protocol

ROOT = Path(__file__).resolve().parents[1]
_n = iter(range(10 ** 6))


def _rig(tmp_path, **over):
    data = {"name": "dev rig", "simulated": True,
            "dispenser": {"timeout_s": 0.4, "drop": {"step_ul": 1.6, "rate_ul_s": 20.0, "max_ul": 15}},
            "camera": {"export_folder": "exports", "width": 48, "height": 40, "mm_per_px": 0.1, "settle_s": 0.0,
                       "export_timeout_s": 10},
            "simulation": {"camera_mode": "fast", "frames": 12, "pre_trigger_frames": 6}, **over}
    p = tmp_path / "rig.yaml"
    p.write_text(yaml.safe_dump(data))
    return load_rig(p)


def test_every_backend_implements_the_protocols(tmp_path):
    sim_rig = open_rig(_rig(tmp_path))
    real_rig = open_rig(_rig(tmp_path, simulated=False))
    ne = open_rig(_rig(tmp_path, simulated=False, dispenser={"backend": "ne1000"}))
    for rig in (sim_rig, real_rig):
        assert isinstance(rig.dispenser, devices.Dispenser)
        assert isinstance(rig.leds, devices.Trigger)
        assert isinstance(rig.camera, devices.Camera)
        assert isinstance(rig.stage, devices.Stage)
    assert isinstance(ne.dispenser, devices.Dispenser)
    assert type(sim_rig.camera).__module__ == "simulators.rig"  # built by the simulators package
    assert type(real_rig.camera).__module__ == "labkit.hardware.manual"
    sim_rig.close()


def test_status_waits_and_reraises():
    st = devices.Status.run(lambda: 42)
    assert st.done and st.success and st.wait() == 42
    bad = devices.Status.run(lambda: 1 / 0, background=True)
    with pytest.raises(ZeroDivisionError):
        bad.wait(5)
    seen = []
    bad.add_callback(lambda s: seen.append(s.success))
    assert seen == [False]


def test_runner_stores_every_devices_read_with_each_drop(tmp_path):
    proto = tmp_path / "p.yaml"
    proto.write_text("name: reads\nsteps:\n  - campaign: {substrates: [PLA], alphas_deg: [30], drops: 2}\n")
    rig = open_rig(_rig(tmp_path))
    rig.simulation.grbl.settings[122] = "1000.000"
    s = Session.create(tmp_path / "s.h5")
    Runner(load_protocol(proto), rig, s, confirm=lambda m: None, log=lambda m: None).run()
    rig.close()
    recs = s.recordings()
    assert len(recs) == 2
    for r in recs:
        dev = r["extra"]["devices"]
        assert set(dev) == {"dispenser", "leds", "camera", "stage"}
        assert dev["stage"]["substrate"]["value"] == "PLA" and dev["stage"]["alpha_deg"]["value"] == 30
        assert dev["leds"]["running"]["value"] is True  # armed while the drop fell
        assert dev["dispenser"]["z_mm"]["timestamp"] > 0 and dev["dispenser"]["state"]["value"] == "Idle"
    assert recs[1]["extra"]["devices"]["dispenser"]["dispensed_ul"]["value"] > \
        recs[0]["extra"]["devices"]["dispenser"]["dispensed_ul"]["value"]


def test_labkit_never_imports_simulators():
    code = ("import sys, labkit, labkit.protocol.runner, labkit.hardware.rig, labkit.demo, labkit.capture, "
            "labkit.hardware.devices; from labkit.config import RigConfig; from labkit.hardware.rig import open_rig; "
            "open_rig(RigConfig()); assert 'simulators' not in sys.modules, 'simulators imported'")
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True,
                       env={"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin"})
    assert r.returncode == 0, r.stderr[-1500:]
    src = "\n".join(p.read_text() for p in (ROOT / "labkit").rglob("*.py"))
    assert src.count("import simulators") == 1  # the one in open_rig, reached only for `simulated: true`


def _pump():
    name = f"ne{next(_n)}"
    sim = simulators.instance("ne1000", name)
    return sim, NE1000Pump(SerialLink(f"sim://ne1000/{name}", "pump", 9600, 0.3)).connect()


def test_ne1000_does_what_a_protocol_asks():
    sim, p = _pump()
    p.prime(2.0, 15.0)
    assert sim.infused_ul == pytest.approx(2.0)
    assert p.dispense_drop(0.5, 15.0, 10.0) == pytest.approx(p.drop_ul)  # no detector: the nominal drop
    assert sim.infused_ul == pytest.approx(p.drop_ul)  # (each dispense clears the pump's counter: CLD INF)
    calls = iter([False, False, True])
    assert p.dispense_drop(0.5, 15.0, 10.0, detached=lambda: next(calls)) == pytest.approx(1.5)
    assert p.set(1.0, 15.0).wait() == pytest.approx(1.0)
    assert p.read()["status"]["value"] == "stopped"
    p.stop()  # confirmed stopped: no error


@pytest.mark.parametrize("fault", ["no_reply", "disconnect", "garbage"])
def test_ne1000_stop_raises_when_the_pump_did_not_stop(fault):
    sim, p = _pump()
    p.send("RAT 60UM")
    p.send("VOL 500")
    p.send("RUN")
    sim.faults.add(fault)
    if fault == "disconnect":
        sim.broken = True
    with pytest.raises(DeviceError, match="stop not confirmed|not stopped"):
        p.stop()
    sim.faults.clear()
    sim.broken = False
    if fault != "garbage":  # the STP never reached the pump: it is indeed still infusing
        sim.advance()
        assert sim.running_since is not None
