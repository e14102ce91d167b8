"""One device layer: every backend implements labkit.hardware.devices' protocols, the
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


# -- one registry of device backends (labkit.hardware.backends) ----------------------------------

from click.testing import CliRunner  # noqa: E402

from labkit.cli import cli  # noqa: E402
from labkit.errors import ConfigError  # noqa: E402
from labkit.hardware import backends  # noqa: E402
from labkit.errors import LabkitError  # noqa: E402
from labkit.hardware.errors import LinkLost  # noqa: E402


def _rig_file(tmp_path, **over) -> Path:
    """A fast simulated rig file (like `_rig`) written to tmp_path/rig.yaml; `over` replaces sections."""
    data = {"name": "dev rig", "simulated": True,
            "dispenser": {"timeout_s": 0.4, "drop": {"step_ul": 1.6, "rate_ul_s": 20.0, "max_ul": 15}},
            "leds": {"timeout_s": 0.4},
            "camera": {"export_folder": "exports", "width": 48, "height": 40, "mm_per_px": 0.1, "settle_s": 0.0,
                       "export_timeout_s": 10},
            "simulation": {"camera_mode": "fast", "frames": 12, "pre_trigger_frames": 6}, **over}
    p = tmp_path / "rig.yaml"
    p.write_text(yaml.safe_dump(data))
    return p


class _ToyDispenser:
    """A dispenser backend registered by a test: no port, counts what it is asked (uL)."""

    def __init__(self, spec, url, log_path):
        self.spec, self.url, self.log_path = spec, url, log_path
        self.pushed_ul, self.stops, self.reconnects = 0.0, 0, 0
        self.is_connected = False
        self.link_dies = False  # the next stop fails on its link (an unplugged cable)

    def connect(self):
        self.is_connected = True
        return self

    def close(self) -> None:
        self.is_connected = False

    def read(self):
        return devices.reading(pushed_ul=self.pushed_ul)

    def describe(self) -> dict:
        return {"backend": "toy", "port": self.url}

    def stop(self) -> None:
        if self.link_dies:
            self.link_dies = False
            raise LinkLost("toy: connection lost")
        self.stops += 1

    def reconnect(self) -> None:
        self.reconnects += 1

    def prime(self, volume_ul, rate_ul_s):
        self.pushed_ul += volume_ul

    def dispense(self, volume_ul, rate_ul_s):
        self.pushed_ul += volume_ul

    def dispense_drop(self, step_ul, rate_ul_s, max_ul) -> float:
        self.pushed_ul += step_ul
        return step_ul

    def check_rate(self, rate_ul_s) -> None:
        pass

    def set(self, volume_ul, rate_ul_s=None):
        return devices.Status.run(lambda: self.dispense(volume_ul, rate_ul_s))


@pytest.fixture
def toy_backend():
    backends.register_backend("dispenser", "toy", _ToyDispenser, "a test's dispenser")
    yield
    backends.unregister_backend("dispenser", "toy")


def test_unknown_backend_is_refused_naming_the_known_ones(tmp_path):
    p = _rig_file(tmp_path, dispenser={"backend": "syringo"})
    with pytest.raises(ConfigError, match=r"rig\.yaml: dispenser\.backend: .*unknown dispenser backend 'syringo'; "
                                          r"known backends: grbl, ne1000"):
        load_rig(p)
    p = _rig_file(tmp_path, leds={"backend": "bnc999"})
    with pytest.raises(ConfigError, match=r"leds\.backend: .*unknown leds backend 'bnc999'; known backends: pulsegen"):
        load_rig(p)
    with pytest.raises(ValueError, match="unknown device role 'camera'"):
        backends.register_backend("camera", "toy", _ToyDispenser)


def test_a_backend_registered_by_a_test_is_built_by_open_rig(tmp_path, toy_backend):
    leds = f"sim://pulsegen/toyleds{next(_n)}"
    p = _rig_file(tmp_path, simulated=False, dispenser={"backend": "toy", "port": "toy://bench"},
                  leds={"port": leds, "timeout_s": 0.4})
    rig = open_rig(load_rig(p))
    d = rig.dispenser
    assert isinstance(d, _ToyDispenser) and isinstance(d, devices.Dispenser)
    assert d.url == "toy://bench" and d.spec.backend == "toy"
    assert rig.leds.gen.link.url == leds  # the other device keeps its own backend
    rig.connect()
    assert d.is_connected
    info = rig.check()
    assert info["dispenser"] == {"ok": True, "backend": "toy", "port": "toy://bench", "pushed_ul": 0.0}
    assert info["leds"]["ok"] and info["leds"]["backend"] == "pulsegen" and info["leds"]["running"] is False
    d.link_dies = True  # a stop that fails on the link: reopened (matched by LinkLost's type) and stopped again
    rep = rig.safe_stop()
    assert rep.summary() == "Motion stopped, LEDs off (dispenser: first stop failed (toy: connection lost); " \
                            "stopped after reconnecting)"
    assert d.reconnects == 1 and d.stops == 1
    assert rep.devices["dispenser"].reconnected and all(s.confirmed for s in rep.devices.values())
    rig.close()
    assert not d.is_connected
    # the simulated rig builds a registered backend only when a simulator stands in for it
    with pytest.raises(ConfigError, match="the simulated rig has no simulator for the dispenser backend 'toy'; "
                                          "simulated dispenser backends: grbl, ne1000"):
        open_rig(load_rig(_rig_file(tmp_path, dispenser={"backend": "toy"})))


def test_a_real_rig_needs_a_port_for_every_device(tmp_path):
    p = _rig_file(tmp_path, simulated=False, dispenser={"backend": "ne1000"})
    rig = open_rig(load_rig(p))  # built (a dry run needs no port) ...
    with pytest.raises(ConfigError, match=rf"{p}: no port for the dispenser \(ne1000\): set dispenser\.port .*; "
                                          rf"{p}: no port for the leds \(pulsegen\): set leds\.port"):
        rig.connect()  # ... but not connected
    assert not rig.connected
    r = CliRunner().invoke(cli, ["rig", "check", str(p), "--json"])
    assert r.exit_code == 1 and "no port for the dispenser (ne1000)" in str(r.exception)
    assert '"error": "' + f"{p}: no port for the leds (pulsegen)" in r.output  # each device says why


def test_ne1000_on_the_simulated_rig_runs_a_drop_series(tmp_path):
    disp = {"backend": "ne1000", "timeout_s": 0.4, "drop": {"step_ul": 1.6, "rate_ul_s": 20.0, "max_ul": 15}}
    rig = open_rig(load_rig(_rig_file(tmp_path, dispenser=disp)))
    assert isinstance(rig.dispenser, NE1000Pump) and rig.simulation.grbl is None
    sim = rig.simulation.ne1000
    assert rig.dispenser.link.url == f"sim://ne1000/{rig.simulation.name}-dispenser"
    proto = tmp_path / "p.yaml"
    proto.write_text("name: ne1000 series\nsteps:\n  - prime: {volume_ul: 6}\n  - drop_series: {drops: 2}\n")
    s = Session.create(tmp_path / "s.h5")
    rep = Runner(load_protocol(proto), rig, s, confirm=lambda m: None, log=lambda m: None).run()
    rig.close()
    recs = s.recordings()
    assert rep.done == 3 and len(recs) == 2
    assert sim.syringe.drops == 3 and rig.simulation.triggers == 2  # the primed drop fell unlit, unrecorded
    assert not rig.simulation.pulsegen.running  # LEDs off at the end
    dev = recs[1]["extra"]["devices"]["dispenser"]
    assert dev["status"]["value"] == "stopped" and dev["infused_ul"]["value"] == pytest.approx(1.6)
    assert all(r["extra"]["pushed_ul"] == pytest.approx(4.8) for r in recs)  # three 1.6 uL steps per drop


@pytest.mark.parametrize("backend", ["grbl", "ne1000"])
def test_every_example_protocol_dry_runs_on_the_simulated_rig(tmp_path, backend):
    cfg = yaml.safe_load((ROOT / "protocols" / "rig_simulated.yaml").read_text())
    cfg["dispenser"]["backend"] = backend
    cfg["camera"]["export_folder"] = str(tmp_path / "exports")
    rig_file = tmp_path / "rig.yaml"
    rig_file.write_text(yaml.safe_dump(cfg))
    protos = [p for p in sorted((ROOT / "protocols").glob("*.yaml")) if p.name != "rig_simulated.yaml"]
    assert len(protos) >= 3
    for p in protos:
        r = CliRunner().invoke(cli, ["run", str(p), "--rig", str(rig_file), "--dry-run",
                                     "--session", str(tmp_path / f"{p.stem}.h5")])
        assert r.exit_code == 0 and "no device touched" in r.output, (p.name, r.output, r.exception)


def test_rig_check_reports_each_device(tmp_path):
    p = _rig_file(tmp_path, dispenser={"backend": "ne1000", "timeout_s": 0.4})
    r = CliRunner().invoke(cli, ["rig", "check", str(p), "--json"])
    assert r.exit_code == 0, r.output
    import json

    info = json.loads(r.output)
    assert list(info) == ["dispenser", "leds", "camera", "stage"] and all(d["ok"] for d in info.values())
    assert info["dispenser"]["backend"] == "ne1000" and info["dispenser"]["firmware"] == "NE1000V3.934"
    assert info["dispenser"]["state"] == "stopped"
    assert info["leds"]["backend"] == "pulsegen" and set(info["leds"]["channels"]) == {"red", "green", "blue"}
    assert info["camera"]["backend"] == "simulated camera" and info["camera"]["mm_per_px"] == 0.1
    # a pulse generator that does not answer: the others are still checked, and the command fails naming it
    p = _rig_file(tmp_path, simulation={"camera_mode": "fast", "faults": {"leds": ["no_reply"]}})
    r = CliRunner().invoke(cli, ["rig", "check", str(p)])
    assert r.exit_code == 1
    assert "dispenser: ok" in r.output and "leds: FAILED" in r.output and "stage: ok" in r.output
    assert str(r.exception).startswith(f"{p}: leds failed: pulse generator: no reply within 0.4 s")


def test_ne1000_pulled_out_mid_series_is_stopped_on_a_reopened_link(tmp_path):
    """The pump's StopNotConfirmed has the LinkLost as its cause: the safe stop reopens by type."""
    disp = {"backend": "ne1000", "timeout_s": 0.4, "drop": {"step_ul": 1.6, "rate_ul_s": 20.0, "max_ul": 15}}
    rig = open_rig(load_rig(_rig_file(tmp_path, dispenser=disp)))
    sim = rig.simulation.ne1000
    proto = tmp_path / "p.yaml"
    proto.write_text("name: unplugged\nsteps:\n  - drop_series: {drops: 3}\n")

    def unplug(k, n, uid):
        if k == 1:
            sim.broken = True
    runner = Runner(load_protocol(proto), rig, Session.create(tmp_path / "s.h5"), confirm=lambda m: None,
                    log=lambda m: None, progress=unplug)
    with pytest.raises(LabkitError, match=r"Motion stopped, LEDs off \(dispenser: first stop failed \(pump: stop "
                                          r"not confirmed \(pump: write to .* failed .*stopped after reconnecting\)"):
        runner.run()
    rig.close()
    assert sim.running_since is None and not rig.simulation.pulsegen.running


_TOY_SIM_MODULE = '''
"""A toy pump's simulator, as a new pump's simulators/<name>.py would be (a test writes it)."""
import simulators.rig
from simulators.base import DeviceSim


class ToyPumpSim(DeviceSim):
    """Answers `ok` to every line."""

    def handle(self, data: bytes) -> None:
        self.reply("ok" * data.count(b"\\n"))


simulators.rig.register_simulator("dispenser", "toy", lambda spec, rig: ("toypump", ToyPumpSim()))
'''


def test_a_new_pumps_simulator_module_plugs_into_the_simulated_rig(tmp_path, toy_backend, monkeypatch):
    """A rig file naming a backend without a simulator yet imports simulators.<backend>, which
    registers its own: the simulated rig then builds the backend's driver on that simulator's port."""
    import sys

    pkg = tmp_path / "plugins"
    pkg.mkdir()
    (pkg / "toy.py").write_text(_TOY_SIM_MODULE)
    monkeypatch.setattr(simulators, "__path__", [*simulators.__path__, str(pkg)])
    monkeypatch.delitem(sys.modules, "simulators.toy", raising=False)
    try:
        rig = open_rig(load_rig(_rig_file(tmp_path, dispenser={"backend": "toy"})))
        url = rig.dispenser.url
        assert url == f"sim://toypump/{rig.simulation.name}-dispenser"
        link = SerialLink(url, "toy", timeout_s=0.5).open()
        assert link.request(b"hi\r\n", b"\r\n") == b"ok"  # the driver's port reaches the toy simulator
        link.close()
        rig.close()
    finally:
        backends.unregister_backend("dispenser", "toy")  # its simulated port too
