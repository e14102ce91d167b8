"""Drivers over the real serial layer against the byte-level simulators.

Byte-exchange tests list exact bytes (PyMeasure style); behaviour tests check physics and limits;
fault tests inject each fault kind.
"""

import re
import time
from pathlib import Path

import pytest
import serial

import simulators
from labkit.errors import DeviceError, SafetyLimitError
from labkit.hardware.grbl import GrblDispenser, GrblError, SyringeConfig
from labkit.hardware.ne1000 import NE1000Pump
from labkit.hardware.pulsegen import LedChannel, LedTrigger, PulseGenerator
from labkit.hardware.serial_link import SerialLink
from simulators.grbl import Syringe as _SimSyringe

TRANSCRIPTS = Path(__file__).parent / "data" / "grbl-1.1h-transcripts.txt"
_n = iter(range(10 ** 6))


def _grbl(faults=(), push_sign=1, **kw):
    """A simulated GRBL controller and a driver on it; `push_sign` is the rig file's push direction."""
    name = f"g{next(_n)}"
    sim = simulators.instance("grbl", name, set(faults), **kw)
    sim.clear_output()  # the power-up banner (the driver resets first anyway)
    return sim, GrblDispenser(SerialLink(f"sim://grbl/{name}", "dispenser", timeout_s=0.5),
                              SyringeConfig(push_sign=push_sign))


def _tx(link):
    return [e.data for e in link.log if e.direction == "TX"]


# ------------------------------------------------------------------ GRBL simulator fidelity
def _transcript_pairs():
    """(sent, answered) pairs from the real-firmware transcripts whose answer is deterministic."""
    pairs = []
    for m in re.finditer(r">> (b'.*?') \n<< (b'.*?')\n", TRANSCRIPTS.read_text()):
        sent, got = eval(m.group(1)), eval(m.group(2))  # noqa: S307 - our own test data: bytes reprs
        if got.startswith(b"error:") or sent in (b"$I\n", b"$\n", b"$G\n"):
            pairs.append((sent, got))
    return pairs


_CHECKED_COMMANDS = (b"$I\n", b"$\n", b"$G\n", b"G99\n", b"X1 X2\n", b"$999=1\n", b"$100=-5\n", b"G1 X1 F0\n",
                     b"$100\n")
_CHECKED_PAIRS = [(s, g) for s, g in _transcript_pairs() if s in _CHECKED_COMMANDS]


def test_transcripts_hold_every_checked_command():
    # an empty parametrize list would skip the fidelity test silently (e.g. a transcript format change)
    assert sorted({s for s, _ in _CHECKED_PAIRS}) == sorted(_CHECKED_COMMANDS)


@pytest.mark.parametrize("sent,expected", _CHECKED_PAIRS)
def test_simulator_answers_like_real_firmware(sent, expected):
    sim = simulators.make("grbl")
    port = serial.serial_for_url("sim://grbl", timeout=0.1)
    port.sim = sim
    sim.clear_output()
    sim.feed(sent)
    assert sim.read(10000) == expected


def test_simulator_status_and_hold_format():
    # the real firmware adds WCO:/Ov: fields and resets a completed hold to Idle (no ALARM:3)
    sim = simulators.make("grbl")
    sim.clear_output()
    sim.feed(b"G21 G91\nG1 Z5 F60\n")
    time.sleep(0.2)
    sim.feed(b"?")
    out = sim.read(1000)
    assert out.startswith(b"ok\r\nok\r\n<Run|MPos:0.000,0.000,0.")
    sim.feed(b"!")
    time.sleep(0.15)  # the firmware decelerates first (Hold:1): 1 mm/s at $122 = 10 mm/s^2 takes 0.1 s
    sim.feed(b"?")
    assert re.fullmatch(rb"<Hold:0\|MPos:0\.000,0\.000,0\.\d{3}\|FS:0,0(\|WCO:[-\d.,]+)?(\|Ov:100,100,100)?>\r\n",
                        sim.read(1000))
    sim.feed(b"\x18")
    assert sim.read(1000) == b"\r\nGrbl 1.1h ['$' for help]\r\n"  # completed hold: Idle, no alarm
    sim.feed(b"?")
    assert sim.read(1000).startswith(b"<Idle|")


def test_simulator_reset_in_motion_alarm3_banner_after_1s_and_lock():
    sim = simulators.make("grbl")
    sim.clear_output()
    sim.feed(b"G91 G1 Z5 F60\n")
    time.sleep(0.05)
    sim.feed(b"\x18")
    assert sim.read(1000) == b"ok\r\nALARM:3\r\n"  # the banner is not there yet
    time.sleep(1.05)
    assert sim.read(1000) == b"\r\nGrbl 1.1h ['$' for help]\r\n[MSG:'$H'|'$X' to unlock]\r\n"
    sim.feed(b"G1 Z1\n")
    assert sim.read(100) == b"error:9\r\n"  # locked until $X


def test_soft_limits_jog_vs_gcode():
    # $20=1 needs homing ($22=1) first (error:10), as transcript 1 shows
    sim = simulators.make("grbl")
    sim.clear_output()
    sim.feed(b"$20=1\n")
    assert sim.read(100) == b"error:10\r\n"
    sim.feed(b"$22=1\n$20=1\n$130=10\n$J=G90 X5 F100\n")
    assert sim.read(100) == b"ok\r\nok\r\nok\r\nerror:15\r\n"
    sim.feed(b"G90 G0 X5\n")
    assert sim.read(100) == b"ALARM:2\r\n"
    sim.feed(b"\x18")  # inside report_alarm_message's 500 ms delay: discarded
    sim.feed(b"?$X\n")
    assert sim.read(100) == b""  # silent until a soft reset
    time.sleep(0.55)
    assert sim.read(100) == b"[MSG:Reset to continue]\r\n"
    sim.feed(b"\x18")
    assert sim.read(200) == b"ok\r\n\r\nGrbl 1.1h ['$' for help]\r\n[MSG:'$H'|'$X' to unlock]\r\n"


def test_simulator_status_follows_dollar10_with_wco_and_ov_cadence():
    sim = simulators.make("grbl")
    sim.clear_output()
    sim.feed(b"G92 Z-2\n?")  # work Z = -2 at machine Z = 0: WCO = 2
    assert sim.read(1000) == b"ok\r\n<Idle|MPos:0.000,0.000,0.000|FS:0,0|WCO:0.000,0.000,2.000>\r\n"
    sim.feed(b"?")
    assert sim.read(1000) == b"<Idle|MPos:0.000,0.000,0.000|FS:0,0|Ov:100,100,100>\r\n"
    sim.feed(b"$10=0\n?")
    assert sim.read(1000) == b"ok\r\n<Idle|WPos:0.000,0.000,-2.000|FS:0,0>\r\n"
    sim.feed(b"$10=3\n?")
    assert sim.read(1000) == b"ok\r\n<Idle|MPos:0.000,0.000,0.000|Bf:15,128|FS:0,0>\r\n"
    reports = []
    for _ in range(20):
        sim.feed(b"?")
        reports.append(sim.read(1000))
    wco = [i for i, r in enumerate(reports) if b"WCO:" in r]
    assert len(wco) == 2 and wco[1] - wco[0] == 10  # idle refresh: every 10 reports
    assert all(b"Ov:" in reports[i + 1] for i in wco)


def test_simulator_dwell_answers_after_motion_and_its_time():
    sim = simulators.make("grbl")
    sim.clear_output()
    sim.feed(b"G91 G1 Z0.5 F300\nG4 P0\n$I\n")  # a 0.45 s move at $122 = 10 mm/s^2
    assert sim.read(100) == b"ok\r\n"  # G4's ok (and the $I behind it) wait for the move
    time.sleep(0.3)
    assert sim.read(1000) == b""
    time.sleep(0.25)
    assert sim.read(1000).startswith(b"ok\r\n[VER:1.1h")
    t0 = time.monotonic()
    sim.feed(b"G4 P1\n")
    while not sim.read(100):
        time.sleep(0.01)
    assert 0.95 < time.monotonic() - t0 < 1.3  # as the firmware: G4 P1 answers after 1 s


def test_simulator_homing_power_up_lock_and_data_commands():
    sim = simulators.make("grbl")
    sim.clear_output()
    sim.feed(b"$H\n")
    assert sim.read(100) == b"error:5\r\n"  # homing off
    sim.feed(b"$N\n$#\n")
    out = sim.read(2000)
    assert out.startswith(b"$N0=\r\n$N1=\r\nok\r\n[G54:0.000,0.000,0.000]\r\n") and b"[TLO:0.000]" in out
    sim.feed(b"$C\n")
    assert sim.read(100) == b"[MSG:Enabled]\r\nok\r\n"
    sim.feed(b"$C\n")
    assert sim.read(200) == b"[MSG:Disabled]\r\nok\r\n\r\nGrbl 1.1h ['$' for help]\r\n"
    homed = simulators.make("grbl", settings={22: 1, 20: 1})
    assert homed.read(200) == b"\r\nGrbl 1.1h ['$' for help]\r\n[MSG:'$H'|'$X' to unlock]\r\n"
    homed.feed(b"?")
    assert homed.read(200).startswith(b"<Alarm|")
    homed.feed(b"$H\n?")
    assert homed.read(200).startswith(b"<Home|")
    time.sleep(0.3)
    homed.feed(b"?")
    assert homed.read(200).startswith(b"ok\r\n<Idle|MPos:-1.000,-1.000,-1.000|")


def test_simulator_early_idle_race_is_reproducible():
    sim = simulators.make("grbl", start_delay_s=0.05)
    sim.clear_output()
    sim.feed(b"G91 G1 Z0.2 F300\n?")
    assert sim.read(1000).startswith(b"ok\r\n<Idle|")  # ok came, the planner has not started
    time.sleep(0.08)
    sim.feed(b"?")
    assert sim.read(1000).startswith(b"<Run|")


def test_simulator_probe_pin_is_live():
    sim = simulators.make("grbl", barrier_s=0.1)
    sim.clear_output()
    sim.feed(b"G91 G1 Z0.35 F600\n")  # 5.8 uL: one drop detaches
    time.sleep(0.45)
    sim.feed(b"?")
    assert sim.syringe.drops == 1 and b"|Pn:P" in sim.read(1000)
    time.sleep(0.15)
    sim.feed(b"?")
    assert b"Pn:" not in sim.read(1000)  # the barrier clears again: a level, not a latch


# ------------------------------------------------------------------ GRBL driver, byte exchanges
def test_connect_byte_exchange():
    sim, d = _grbl()
    d.connect()
    tx = _tx(d.link)
    assert tx[:4] == [b"\x18", b"G21 G91\n", b"$I\n", b"$$\n"]  # preamble right after the reset
    assert d.firmware == "[VER:1.1h.20190830:]"
    assert d.settings[110] == 500.0 and d.settings[132] == 200.0


def test_dispense_byte_exchange_and_volume():
    sim, d = _grbl()
    d.connect()
    n = len(d.link.log)
    ul_per_mm = d.syringe.ul_per_mm
    d.dispense(ul_per_mm * 0.1, 5.0)  # exactly 0.1 mm of plunger
    tx = _tx(type("L", (), {"log": d.link.log[n:]})())
    assert tx[0] == f"G1 Z0.1000 F{5.0 / ul_per_mm * 60:.3f}\n".encode()
    # completion is the ok of a G4 P0 dwell (the first `?` Idle is not trusted)
    assert tx[1] == b"G4 P0\n" and set(tx[2:]) == {b"?"}  # then only status polls until its ok
    assert sim.pos[2] == pytest.approx(0.1)
    assert d.position_mm == pytest.approx(0.1)


def test_refusals_send_nothing():
    sim, d = _grbl()
    d.connect()
    n = len(d.link.log)
    for vol, rate in ((-1.0, 1.0), (1.0, 0.0), (1.0, 1e4), (1e5, 1.0), (float("nan"), 1.0)):
        with pytest.raises(SafetyLimitError):
            d.dispense(vol, rate)
    with pytest.raises(SafetyLimitError, match="past its start"):
        d.retract(1.0)
    assert len(d.link.log) == n


def test_max_flow_capped_by_firmware_rate():
    sim, d = _grbl()
    sim.settings[112] = "30.000"  # 30 mm/min
    d.connect()
    assert d.syringe.max_flow_ul_s == pytest.approx(30 / 60 * d.syringe.ul_per_mm)


def test_dispense_drop_detaches_at_tates_law():
    sim, d = _grbl()
    d.connect()
    pushed = d.dispense_drop(step_ul=0.25, rate_ul_s=10.0)
    assert sim.syringe.drops == 1
    assert pushed == pytest.approx(sim.syringe.detach_ul, abs=0.25)
    assert 4.0 < sim.syringe.detach_ul < 5.5  # D0 ~ 2.1 mm for water on a 0.31 mm cannula


def test_error_codes_are_explained():
    sim, d = _grbl()
    d.connect()
    with pytest.raises(GrblError, match=r"error:20 \(unsupported or invalid G-code"):
        d.command("G99")


# ------------------------------------------------------------------ GRBL faults, driver level
def test_fault_no_reply():
    sim, d = _grbl(["no_reply"])
    with pytest.raises(DeviceError, match="no GRBL banner"):
        d.connect()


def test_fault_garbage():
    sim, d = _grbl()
    d.connect()
    sim.faults.add("garbage")
    with pytest.raises(DeviceError):
        d.command("$I")


def test_fault_lost_terminator():
    sim, d = _grbl()
    d.connect()
    sim.faults.add("lost_terminator")
    with pytest.raises(DeviceError, match="incomplete reply b'ok'"):
        d.command("G21")


def test_fault_disconnect_mid_move():
    sim, d = _grbl(["disconnect"])
    d.connect()
    with pytest.raises(DeviceError, match="connection lost|write .* failed"):
        d.dispense(2.0, 2.0)
    d.link.reconnect(attempts=1)
    d.abort()
    time.sleep(0.05)
    assert not sim.queue and sim.state in ("Idle", "Alarm")


def test_fault_alarm_resets_controller():
    sim, d = _grbl(["alarm"])
    d.connect()
    with pytest.raises(GrblError, match="ALARM:1 .*hard limit"):
        d.dispense(1.0, 5.0)
    assert not sim.alarm_silent and not sim.queue  # 0x18 was sent, firmware talks again
    assert d.command("$I")


def test_fault_stall_stops_motion():
    sim, d = _grbl(["stall"])
    d.stall_s = 0.2
    d.connect()
    with pytest.raises(DeviceError, match="stalled"):
        d.dispense(2.0, 5.0)
    assert not sim.queue


def test_fault_slow_replies():
    sim, d = _grbl(["slow"], slow_s=0.2)
    d.connect()  # 0.5 s timeout: slow but in time
    sim.slow_s = 1.0
    with pytest.raises(DeviceError, match="no reply within 0.5 s"):
        d.command("$I")


def test_serial_link_open_error_and_dtr(monkeypatch):
    link = SerialLink("sim://nonesuch", "x")
    with pytest.raises(DeviceError, match="cannot open sim://nonesuch"):
        link.open()
    with pytest.raises(DeviceError, match="not open"):
        SerialLink("sim://grbl", "x").write(b"?")
    # DTR and RTS must already be low when the port opens (DTR high on open resets an Arduino-based
    # controller such as GRBL): record their state at the moment of open on a loop:// port
    from serial.urlhandler.protocol_loop import Serial as LoopSerial

    seen = []

    class Recording(LoopSerial):
        def open(self):
            seen.append((self.dtr, self.rts))
            super().open()

    def fake_for_url(url, do_not_open=False, **kw):
        port = Recording(**kw)
        port.port = "loop://"
        return port

    monkeypatch.setattr(serial, "serial_for_url", fake_for_url)
    opened = SerialLink("loop://", "x").open()
    try:
        assert seen == [(False, False)]
        assert opened._port.dtr is False and opened._port.rts is False
    finally:
        opened.close()


# ------------------------------------------------------------------ pulse generator
def _pg(faults=()):
    name = f"p{next(_n)}"
    sim = simulators.instance("pulsegen", name, set(faults))
    return sim, PulseGenerator(SerialLink(f"sim://pulsegen/{name}", "pulse generator", timeout_s=0.5))


def test_led_trigger_byte_exchange():
    sim, g = _pg()
    g.connect()
    t = LedTrigger(g, {"red": LedChannel(1, 20e-6)}, fps=7500)
    n = len(g.link.log)
    t.configure()
    tx = [e.data for e in g.link.log[n:] if e.direction == "TX"]
    assert tx == [b":PULSE0:STAT 0\r\n", b":PULSE0:MOD NORM\r\n", b":PULSE0:TRIG:MOD TRIG\r\n",
                  b":PULSE0:TRIG:EDG RIS\r\n", b":PULSE1:WIDT 2e-05\r\n", b":PULSE1:DEL 0\r\n",
                  b":PULSE1:SYNC T0\r\n", b":PULSE1:STAT 1\r\n", b":PULSE1:WIDT?\r\n", b":PULSE1:DEL?\r\n",
                  b":PULSE1:STAT?\r\n"]
    t.arm()
    assert sim.led_on(1)
    t.all_off()
    assert not sim.running and sim.ch[1]["STAT"] == "0"


def test_led_limits_refused_before_sending():
    sim, g = _pg()
    g.connect()
    t = LedTrigger(g, {"red": LedChannel(1, 20e-6, max_width_s=50e-6, max_duty=0.2)}, fps=7500)
    n = len(g.link.log)
    with pytest.raises(SafetyLimitError, match="exceeds its limit 50.00 us"):
        t.configure({"red": {"width_s": 60e-6}})
    with pytest.raises(SafetyLimitError, match=r"duty 30\.0 %"):
        t.configure({"red": {"width_s": 40e-6}})
    assert len(g.link.log) == n


def test_scpi_errors_and_running_state():
    sim, g = _pg()
    g.connect()
    with pytest.raises(DeviceError, match=r"\?9 \(value out of bounds\)"):
        g.set(":PULSE1:WIDT", "1e-12")
    with pytest.raises(DeviceError, match=r"\?3"):
        g.set(":PULSE1:FOO", "1")
    g.set(":PULSE0:STAT", "1")
    with pytest.raises(DeviceError, match=r"\?8"):
        g.set(":PULSE1:WIDT", "1e-5")


# ------------------------------------------------------------------ NE-1000
def test_ne1000_dispense_and_errors():
    name = f"n{next(_n)}"
    sim = simulators.instance("ne1000", name)
    p = NE1000Pump(SerialLink(f"sim://ne1000/{name}", "pump", 9600, 0.5)).connect()
    assert p.version.startswith("NE1000")
    assert p.dispense(1.5, 15.0) == pytest.approx(1.5)
    assert sim.infused_ul == pytest.approx(1.5)
    with pytest.raises(DeviceError, match=r"\?OOR"):
        p.send("DIA 999")
    sim.faults.add("stall")
    with pytest.raises(DeviceError, match="A\\?S \\(motor stalled\\)"):
        p.dispense(1.0, 10.0)


# ------------------------------------------------------------------ simulators as processes
def test_simulator_on_a_pty_with_the_production_driver():
    import subprocess
    import sys

    proc = subprocess.Popen([sys.executable, "-m", "simulators", "grbl", "--pty", "--max-seconds", "20"],
                            stdout=subprocess.PIPE, text=True)
    try:
        path = proc.stdout.readline().strip()
        assert path.startswith("/dev/")
        d = GrblDispenser(SerialLink(path, "dispenser", timeout_s=1.0)).connect()
        assert d.firmware.startswith("[VER:1.1h")
        d.dispense(1.0, 10.0)
        assert d.status().state == "Idle"
        d.close()
    finally:
        proc.kill()


def test_simulator_on_tcp():
    import socket as s
    import subprocess
    import sys

    with s.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    proc = subprocess.Popen([sys.executable, "-m", "simulators", "pulsegen", "--tcp", str(port), "--max-seconds", "20"],
                            stdout=subprocess.PIPE, text=True)
    try:
        url = proc.stdout.readline().strip()
        g = PulseGenerator(SerialLink(url, "pulse generator", timeout_s=1.0)).connect()
        assert g.idn.startswith("BNC,575")
        g.set(":PULSE1:WIDT", "2e-05")
        assert float(g.query(":PULSE1:WIDT")) == pytest.approx(2e-5)
        g.close()
    finally:
        proc.kill()


def test_ne1000_safe_mode_crc_and_watchdog():
    from labkit.hardware.ne1000 import crc16, safe_packet

    assert safe_packet(b"SAF0") == b"\x02\x08SAF0\x55\x43\x03"  # the manual's example packet
    assert crc16(b"SAF0") == 0x5543
    name = f"n{next(_n)}"
    sim = simulators.instance("ne1000", name)
    p = NE1000Pump(SerialLink(f"sim://ne1000/{name}", "pump", 9600, 0.5)).connect()
    p.enable_safe_mode(1)
    assert sim.safe and p.safe_mode
    assert p.send("VER").data.startswith("NE1000")  # framed and CRC-checked both ways
    tx = [e.data for e in p.link.log if e.direction == "TX"][-1]
    assert tx == safe_packet(b"0VER")
    sim.feed(b"\x02\x07VER\x00\x00\x03")  # corrupted CRC from a noisy line
    assert b"?COM" in sim.read(100)
    p.send("RAT 60UM")
    p.send("VOL 100")
    p.send("RUN")
    time.sleep(1.3)  # the host falls silent: the watchdog stops the pump
    sim.advance()
    assert sim.alarm == "T" and sim.running_since is None
    with pytest.raises(DeviceError, match=r"A\?T \(safe-mode communication timeout\)"):
        p.send("DIS")
    p.send("STP")
    p.disable_safe_mode()
    assert not sim.safe and p.send("VER").data.startswith("NE1000")


def test_third_party_nesp_lib_drives_the_ne1000_simulator_on_a_pty():
    """Fidelity check: nesp-lib (PyPI), written against real pumps, works unchanged."""
    import subprocess
    import sys

    nesp_lib = pytest.importorskip("nesp_lib")
    proc = subprocess.Popen([sys.executable, "-m", "simulators", "ne1000", "--pty", "--max-seconds", "30"],
                            stdout=subprocess.PIPE, text=True)
    try:
        pump = nesp_lib.Pump(nesp_lib.Port(proc.stdout.readline().strip()))
        assert pump.model_number == 1000 and pump.firmware_version == (3, 934)
        pump.syringe_diameter_mm = 4.61
        assert pump.syringe_diameter_mm == pytest.approx(4.61)
        pump.pumping_direction = nesp_lib.PumpingDirection.INFUSE
        pump.pumping_volume_ml = 0.002
        pump.pumping_rate_ml_per_min = 0.6
        pump.run()  # waits while the pump runs
        assert pump.volume_infused_ml == pytest.approx(0.002)
        pump.safe_mode_timeout_s = 5  # safe mode: CRC framing both ways
        assert pump.safe_mode_timeout_s == 5 and pump.status == nesp_lib.Status.STOPPED
        pump.safe_mode_timeout_s = 0
    finally:
        proc.kill()


# ------------------------------------------------------------------ GRBL as the real firmware behaves
def test_driver_with_wpos_reports_and_a_work_offset():
    sim, d = _grbl(settings={10: 0})
    sim.g92 = (0.0, 0.0, 5.0)  # WCO 5: WPos = MPos - 5
    d.connect()
    assert d.wco == (0.0, 0.0, 5.0)  # read from $# at connect
    d.dispense(d.syringe.ul_per_mm * 0.1, 5.0)
    assert d.status().z_mm == pytest.approx(0.1) and sim.pos[2] == pytest.approx(0.1)


def test_early_idle_race_does_not_end_a_move():
    """The planner starts 80 ms after `ok`: the first `?` says Idle; trusting it (the old driver)
    returned with the plunger still to move; the G4 P0 dwell's ok does not."""
    sim, d = _grbl(start_delay_s=0.08)
    d.connect()
    n = len(d.link.log)
    d.command(f"G1 Z0.0480 F{5.0 / d.syringe.ul_per_mm * 60:.3f}")  # 12 steps
    assert d.status().state == "Idle" and sim.pos[2] == 0.0  # the race, reproduced
    d.wait_idle()
    assert sim.pos[2] == pytest.approx(0.048) and not sim.queue
    d.dispense(d.syringe.ul_per_mm * 0.048, 5.0)
    assert sim.pos[2] == pytest.approx(0.096) and not sim.queue  # done when dispense() returns
    assert b"G4 P0\n" in _tx(type("L", (), {"log": d.link.log[n:]})())


def test_homing_enabled_starts_in_alarm_and_is_reported():
    sim, d = _grbl(settings={22: 1}, push_sign=-1)
    d.connect()
    assert d.needs_homing and d.state == "Alarm" and sim.locked  # no silent $X
    assert b"$X\n" not in _tx(d.link)
    with pytest.raises(DeviceError, match=r"homing is enabled \(\$22=1\).*home it first: labkit rig home "
                                          r"RIG_FILE \(or unlock without homing: labkit rig unlock RIG_FILE\)"):
        d.dispense(1.0, 5.0)
    st = d.home()
    assert not d.needs_homing and st.state == "Idle" and st.z_mm == pytest.approx(-1.0)


def test_soft_limits_push_into_negative_machine_space_and_check_travel():
    sim, d = _grbl(settings={22: 1, 20: 1, 132: 3.0}, syringe=_SimSyringe(push_sign=-1), push_sign=-1)
    d.connect()
    d.home()
    assert d.push_sign == -1  # the rig file's push direction: away from the home switch
    d.dispense(d.syringe.ul_per_mm * 0.5, 10.0)
    assert sim.pos[2] == pytest.approx(-1.5) and not sim.alarm_silent  # no ALARM:2
    n = len(d.link.log)
    with pytest.raises(SafetyLimitError, match=r"leaves GRBL's machine space \[-3, 0\] mm \(\$20=1, \$132=3\)"):
        d.dispense(d.syringe.ul_per_mm * 2.0, 10.0)
    assert b"G1" not in b"".join(_tx(type("L", (), {"log": d.link.log[n:]})()))  # nothing moved
    assert sim.syringe.pendant_ul > 0 or sim.syringe.drops  # -Z really pushed liquid


def test_inches_and_steps_disagreeing_with_the_rig_file_are_refused():
    sim, d = _grbl(settings={13: 1})
    with pytest.raises(DeviceError, match=r"\$13=1 makes GRBL report inches"):
        d.connect()
    sim, d = _grbl(settings={102: 400})
    with pytest.raises(DeviceError, match=r"\$102 = 400 steps/mm disagrees with the rig file's "
                                          r"dispenser.syringe.steps_per_mm = 250"):
        d.connect()


def test_alarm_recovery_waits_500ms_and_gets_the_banner():
    sim, d = _grbl(["alarm"])
    d.connect()
    t0 = time.monotonic()
    with pytest.raises(GrblError, match=r"ALARM:1 .*motion stopped and controller reset"):
        d.dispense(1.0, 5.0)
    assert time.monotonic() - t0 >= 0.5 and not sim.alarm_silent and not sim.locked
    assert d.command("$I")


def test_dispense_drop_refuses_a_blocked_light_barrier():
    sim, d = _grbl()
    d.connect()
    sim.barrier_until = time.monotonic() + 5.0  # something sits in the light barrier
    with pytest.raises(DeviceError, match=r"light barrier \(probe pin, Pn:P\) is blocked before the drop"):
        d.dispense_drop(step_ul=0.25, rate_ul_s=10.0)
    assert sim.syringe.pendant_ul == 0.0  # nothing pushed


def test_stop_from_a_second_thread_does_not_race_the_move():
    import threading

    sim, d = _grbl()
    d.connect()
    errors = []

    def move():
        try:
            d.dispense(d.syringe.ul_per_mm * 5.0, 10.0)  # 5 mm: several seconds
        except DeviceError as exc:
            errors.append(exc)
    t = threading.Thread(target=move)
    t.start()
    time.sleep(0.3)
    d.stop()  # from this thread, while the mover owns the replies
    t.join(5)
    assert not t.is_alive() and errors and "stopped on request" in str(errors[0])
    assert not sim.queue and sim.state == "Idle"  # held, then reset in a completed hold: no ALARM:3
    assert d.command("$I")  # the link is in step: no reply was stolen
    z = sim.pos[2]
    time.sleep(0.1)
    sim.advance()
    assert sim.pos[2] == z


def test_rig_check_reports_alarm_and_needs_homing(tmp_path):
    import yaml

    from labkit.config import load_rig
    from labkit.hardware.rig import open_rig
    from simulators.grbl import GrblSim

    p = tmp_path / "rig.yaml"
    p.write_text(yaml.safe_dump({"simulated": True, "camera": {"export_folder": "exports"},
                                 "dispenser": {"syringe": {"push_direction": "-Z"}},
                                 "simulation": {"camera_mode": "fast"}}))
    rig = open_rig(load_rig(p))
    assert rig.dispenser.push_sign == -1  # the rig file's push_direction reaches the driver
    homed = GrblSim(settings={22: 1})  # this controller has homing enabled: power-up in Alarm
    simulators.put("grbl", f"{rig.simulation.name}-dispenser", homed)
    rig.connect()
    info = rig.check()
    rig.close()
    assert info["dispenser"]["state"] == "Alarm (needs homing: $22=1)" and info["dispenser"]["needs_homing"]
    assert homed.locked  # not unlocked behind the operator's back


class _CountingPort:
    """A stand-in pyserial port that counts read calls (checks SerialLink reads in chunks)."""

    def __init__(self, data: bytes):
        self.data, self.reads = bytearray(data), 0

    @property
    def in_waiting(self):
        return len(self.data)

    def read(self, n=1):
        self.reads += 1
        out = bytes(self.data[:n])
        del self.data[:n]
        return out


def test_serial_link_reads_in_chunks_and_keeps_its_log_file_open(tmp_path):
    link = SerialLink("sim://grbl", "x", log_path=tmp_path / "x.log")
    link.open()
    logf = link._logf
    reply = b"$0=10\r\n" * 40 + b"ok\r\n"
    port = _CountingPort(reply)
    link._port = port
    lines = [link.read_until(b"\r\n") for _ in range(41)]
    assert lines[-1] == b"ok" and port.reads <= 2  # one chunk, not 284 one-byte reads
    link._port = None
    assert link._logf is logf  # one open file for the whole connection
    link.close()
    assert (tmp_path / "x.log").read_text().count(" RX ") == 41


# ------------------------------------------------------------------ GRBL: what the real firmware still caught
def _sent(d, n):
    """The bytes the driver wrote since log entry `n`."""
    return [e.data for e in d.link.log[n:] if e.direction == "TX"]


def test_garbled_status_report_is_polled_again_then_a_device_error():
    from labkit.hardware.errors import GarbledReply

    sim, d = _grbl()
    d.connect()
    sim.garble_reports = 1  # '<Idle|MPos:0.000,0.000,0..000|...>': line noise
    n = len(d.link.log)
    assert d.status().z_mm == 0.0
    assert _sent(d, n) == [b"?", b"?"]  # polled again
    sim.garble_reports = 3
    with pytest.raises(GarbledReply, match=r"garbled status report '<Idle\|MPos:0\.000,0\.000,0\.\.000") as exc:
        d.status()
    assert isinstance(exc.value, DeviceError) and not isinstance(exc.value, ValueError)
    assert exc.value.reply.startswith("<Idle|MPos:")
    for bad in ("<Idle|MPos:0.000,0.000|FS:0,0>", "<Idle|MPos:0.000,0.000,1.0.0|FS:0,0>",
                "<Idel|MPos:0.000,0.000,0.000|FS:0,0>", "<Idle|MPos:0.000,0.000,0.000|FS:0,x>",
                "<Idle|MPos:0.000,0.000,0.000|FS:0,0|Zz:1>", "<Run|MPos:0.000,0.000,0.000|FS:0,0"):
        with pytest.raises(GarbledReply):
            d._status_line(bad)
    sim.garble_reports = 2  # during a move: skipped, the move finishes
    d.dispense(d.syringe.ul_per_mm * 0.2, 10.0)
    assert sim.pos[2] == pytest.approx(0.2) and d.position_mm == pytest.approx(0.2)


def test_move_timeout_follows_the_moves_own_length_and_feed():
    sim, d = _grbl()
    d.connect()
    # a 70 uL prime at 1 uL/s (the 60 s fixed timeout stopped it): 4.19 mm at 3.6 mm/min = 70 s
    mm = 70.0 / d.syringe.ul_per_mm
    assert 70.0 < d.move_duration_s(mm, 1.0 / d.syringe.ul_per_mm * 60) < 70.5
    assert d.move_duration_s(0.5, 60.0) == pytest.approx(0.5 + 0.1)  # 0.5 mm at 1 mm/s, $122 = 10 mm/s^2
    d.move_margin_s = 0.4
    d.dispense(d.syringe.ul_per_mm * 1.5, d.syringe.ul_per_mm)  # 1.6 s: longer than the margin alone
    assert sim.pos[2] == pytest.approx(1.5)
    sim.settings[122] = "0.500"  # the motor accelerates slower than the controller said: 2 s, not 0.6 s
    t0 = time.monotonic()
    with pytest.raises(DeviceError, match=r"move did not finish within 1\.0 s \(its own 0\.6 s at the commanded "
                                          r"feed \+ 0\.4 s\); stopped"):
        d.dispense(d.syringe.ul_per_mm * 0.5, d.syringe.ul_per_mm)
    assert time.monotonic() - t0 < 2.5 and not sim.queue
    assert d.position_mm == pytest.approx(sim.pos[2], abs=0.004)  # re-read from MPos after the stop


def test_time_in_a_resumed_hold_does_not_count_and_a_hold_never_resumed_is_named():
    import threading

    sim, d = _grbl()
    d.connect()
    d.move_margin_s = 0.3

    def hold_then(resume_after):
        time.sleep(0.2)
        sim.feed(b"!")
        if resume_after is not None:
            time.sleep(resume_after)
            sim.feed(b"~")
    t = threading.Thread(target=hold_then, args=(0.8,))
    t.start()
    d.dispense(d.syringe.ul_per_mm * 0.6, d.syringe.ul_per_mm)  # 0.7 s of motion + 0.8 s held
    t.join()
    assert sim.pos[2] == pytest.approx(0.6)  # finished although 1.5 s > 0.7 s + 0.3 s margin
    d.hold_timeout_s = 0.5
    t = threading.Thread(target=hold_then, args=(None,))
    t.start()
    with pytest.raises(DeviceError, match=r"feed hold \(Hold:0\) at Z=0\.\d+ mm not resumed within 0\.5 s "
                                          r"\(a hold button, or '!' from another program\?\); motion stopped"):
        d.dispense(d.syringe.ul_per_mm * 2.0, d.syringe.ul_per_mm)
    t.join()
    assert not sim.queue and sim.state == "Idle"  # reset in the completed hold
    assert 0.6 < d.position_mm < 2.6 and d.position_mm == pytest.approx(sim.pos[2])


def test_a_rate_below_grbls_minimum_feed_is_refused_naming_the_minimum():
    sim, d = _grbl()
    d.connect()
    assert d.syringe.min_flow_ul_s == pytest.approx(d.syringe.ul_per_mm / 60)  # 1 mm/min: 0.278 uL/s
    n = len(d.link.log)
    with pytest.raises(SafetyLimitError, match=r"flow 0\.05 uL/s is below GRBL's minimum feed of 1 mm/min = "
                                               r"0\.2782 uL/s for this syringe \(4\.61 mm bore\)"):
        d.dispense(1.0, 0.05)
    d.position_mm = 1.0
    with pytest.raises(SafetyLimitError, match="below GRBL's minimum feed"):
        d.retract(1.0, 0.2)
    d.position_mm = 0.0
    assert len(d.link.log) == n  # nothing sent
    d.dispense(0.1, 0.3)  # just above the minimum: accepted
    assert sim.queue == [] and sim.pos[2] > 0


def test_moves_are_whole_steps_as_the_firmware_moves():
    sim, d = _grbl()
    d.connect()
    n = len(d.link.log)
    d.dispense(0.12, 5.0)  # 0.12 uL = 0.0072 mm = 1.8 steps: the firmware moves 2 steps = 0.008 mm
    assert _sent(d, n)[0].startswith(b"G1 Z0.0080 F")
    assert sim.pos[2] == pytest.approx(0.008) and d.position_mm == pytest.approx(0.008)
    with pytest.raises(SafetyLimitError, match=r"0\.02 uL is 1\.20 um of plunger travel, which rounds to no motor "
                                               r"step \(one step: 4\.00 um = 0\.0668 uL\)"):
        d.dispense(0.02, 5.0)
    pushed = d.dispense_drop(step_ul=0.25, rate_ul_s=10.0)  # 0.25 uL = 3.7 steps: 4 steps = 0.267 uL each
    assert pushed == pytest.approx(round(pushed / (4 / 250 * d.syringe.ul_per_mm)) * 4 / 250 * d.syringe.ul_per_mm)
    assert d.position_mm == pytest.approx(sim.pos[2])
    # the simulator rounds as the planner does: from the parser's unrounded position
    raw = simulators.make("grbl")
    raw.clear_output()
    raw.feed(b"G91 G1 Z0.005 F600\nG1 Z0.005\nG4 P0\n")  # 1.25 steps, then 2.5 steps in all
    time.sleep(0.1)
    assert raw.read(100) == b"ok\r\nok\r\nok\r\n" and raw.pos[2] == pytest.approx(0.012)  # 1 + 2 steps


def test_push_direction_is_the_rig_files_and_toward_the_home_switch_is_refused_at_connect():
    sim, d = _grbl(settings={22: 1})  # homes toward +Z, the retracted end: pushing is -Z
    with pytest.raises(DeviceError, match=r"dispenser.syringe.push_direction \+Z points at the home switch: with "
                                          r"homing on \(\$22=1\) Z homes to its \+ end \(\$23=0\).*set push_direction: "
                                          r"-Z \(nothing was moved\)"):
        d.connect()
    assert b"G1" not in b"".join(_tx(d.link))
    sim, d = _grbl(settings={22: 1, 20: 1, 23: 4}, push_sign=-1)  # $23 inverts Z: homes to the - end
    with pytest.raises(DeviceError, match=r"push_direction -Z points at the home switch: with homing on \(\$22=1\) "
                                          r"machine space \[-200, 0\] mm \(\$20=1\), Z homes to its - end \(\$23=4\)"
                                          r".*set push_direction: \+Z"):
        d.connect()
    sim, d = _grbl(settings={22: 1, 23: 4}, push_sign=1)
    d.connect()
    sim, d = _grbl(push_sign=-1, syringe=_SimSyringe(push_sign=-1))  # homing off: any wiring; the same both ways
    d.connect()
    d.dispense(d.syringe.ul_per_mm * 0.2, 10.0)
    assert sim.pos[2] == pytest.approx(-0.2) and d.position_mm == pytest.approx(0.2)
    assert sim.syringe.pendant_ul == pytest.approx(0.2 * d.syringe.ul_per_mm)


def test_push_direction_in_the_rig_file(tmp_path):
    from labkit.config import load_rig
    from labkit.errors import ConfigError
    from labkit.hardware.rig import open_rig

    root = Path(__file__).resolve().parents[1]
    cfg = load_rig(root / "protocols" / "rig_simulated.yaml")
    assert cfg.dispenser.syringe.push_direction == "+Z"
    p = tmp_path / "rig.yaml"
    p.write_text("dispenser:\n  syringe:\n    push_direction: -Z\n")
    rig = open_rig(load_rig(p))
    assert rig.dispenser.syringe.push_sign == -1
    p.write_text("dispenser:\n  syringe:\n    push_direction: down\n")
    with pytest.raises(ConfigError, match=r"dispenser\.syringe\.push_direction: Input should be '\+Z' or '-Z'"):
        load_rig(p)


def test_reset_waits_for_reset_to_continue_and_resets_again_when_discarded(monkeypatch):
    import labkit.hardware.grbl as grbl

    sim, d = _grbl(["alarm"], alarm_window_s=1.0)  # a loaded host: the alarm window lasts 1 s
    d.connect()
    n = len(d.link.log)
    t0 = time.monotonic()
    with pytest.raises(GrblError, match=r"ALARM:1 .*motion stopped and controller reset"):
        d.dispense(1.0, 5.0)
    assert time.monotonic() - t0 >= 1.0 and not sim.alarm_silent
    assert _sent(d, n).count(b"\x18") == 1  # one reset, right after [MSG:Reset to continue]
    assert d.command("$I")
    # a driver that stops waiting for the message too early: its reset is discarded; the message
    # then shows the window has ended and the reset is sent again
    monkeypatch.setattr(grbl, "ALARM_MESSAGE_WAIT_S", 0.6)
    sim.faults.add("alarm")
    n = len(d.link.log)
    with pytest.raises(GrblError, match=r"ALARM:1 .*motion stopped and controller reset"):
        d.dispense(1.0, 5.0)
    assert _sent(d, n).count(b"\x18") == 2 and not sim.alarm_silent
    assert d.command("$I")


def test_connect_to_a_controller_left_silent_by_an_alarm():
    """`rig check` right after a firmware ALARM:2: the first reset lands in the alarm window."""
    sim, d = _grbl(alarm_window_s=0.8)
    sim._alarm(2)  # another program drove it past a soft limit just now
    sim.clear_output()
    d.connect()
    assert d.firmware.startswith("[VER:1.1h") and not sim.alarm_silent
    assert _tx(d.link).count(b"\x18") == 2


def test_position_is_resynchronised_from_mpos_after_a_stop_and_carried_over():
    import threading

    sim, d = _grbl()
    d.connect()
    t = threading.Thread(target=lambda: (time.sleep(0.3), d.stop()))
    t.start()
    with pytest.raises(DeviceError, match="stopped on request"):
        d.dispense(d.syringe.ul_per_mm * 5.0, 10.0)
    t.join()
    assert 0 < d.position_mm < 5.0 and d.position_mm == pytest.approx(sim.pos[2])
    state = d.plunger_state()
    d.close()
    d2 = GrblDispenser(SerialLink(d.link.url, "dispenser", timeout_s=0.5), SyringeConfig())
    d2.restore_plunger(state)  # the next process, same power cycle: MPos kept
    d2.connect()
    assert d2.position_mm == pytest.approx(state["position_mm"])
    left = d2.syringe.travel_mm - d2.position_mm
    with pytest.raises(SafetyLimitError, match="are left; refill"):
        d2.dispense((left + 0.1) * d2.syringe.ul_per_mm, 10.0)
    sim.pos = (0.0, 0.0, 0.0)  # a power cycle: MPos back at 0, the stored travel is kept
    d2.restore_plunger(state)
    assert d2.position_mm == pytest.approx(state["position_mm"])


def test_rig_unlock_asks_refuses_without_a_terminal_and_sends_x(tmp_path, monkeypatch):
    import yaml
    from click.testing import CliRunner

    import labkit.hardware.rig as hw_rig
    from labkit.cli import cli
    from labkit.errors import LabkitError
    from simulators.grbl import GrblSim

    p = tmp_path / "rig.yaml"
    p.write_text(yaml.safe_dump({"simulated": True, "camera": {"export_folder": "exports"},
                                 "dispenser": {"syringe": {"push_direction": "-Z"}},
                                 "simulation": {"camera_mode": "fast"}}))
    (tmp_path / "exports").mkdir()
    homed = []
    real_open_rig = hw_rig.open_rig

    def open_rig(cfg, *a, **kw):  # this controller has homing on: power-up in Alarm
        rig = real_open_rig(cfg, *a, **kw)
        homed.append(GrblSim(settings={22: 1}))
        simulators.put("grbl", f"{rig.simulation.name}-dispenser", homed[-1])
        return rig
    monkeypatch.setattr(hw_rig, "open_rig", open_rig)
    r = CliRunner().invoke(cli, ["rig", "unlock", str(p)])  # stdin is no terminal here
    assert isinstance(r.exception, LabkitError) and not homed  # refused before any device was built
    assert "stdin is not a terminal; pass --yes" in str(r.exception) and "$X" in str(r.exception)
    r = CliRunner().invoke(cli, ["rig", "unlock", str(p), "--yes"])
    assert r.exit_code == 0, r.output
    assert "unlocked without homing (Alarm -> Idle)" in r.output
    assert not homed[-1].locked and b"$X\n" in b"".join(homed[-1].rx_log)
    # the driver call behind it
    sim, d = _grbl(settings={22: 1}, push_sign=-1)
    d.connect()
    assert d.needs_homing
    st = d.unlock()
    assert st.state == "Idle" and not d.needs_homing and not sim.locked
    d.dispense(d.syringe.ul_per_mm * 0.1, 5.0)
    assert sim.pos[2] == pytest.approx(-0.1)
