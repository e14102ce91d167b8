"""Drivers against bytes nobody here wrote: real GRBL 1.1h transcripts (tests/data) and the byte
examples of the BNC 575 and NE-1000 manuals, played back through a real pyserial port
(`replay://`, simulators.replay), in the manner of PyMeasure's `expected_protocol`."""

import time
from pathlib import Path

import pytest

import simulators  # noqa: F401 - registers the sim:// and replay:// handlers
from labkit.errors import DeviceError
from labkit.hardware.grbl import GrblDispenser, GrblError, SyringeConfig
from labkit.hardware.ne1000 import NE1000Pump
from labkit.hardware.pulsegen import PulseGenerator
from labkit.hardware.serial_link import SerialLink
from simulators import replay

TRANSCRIPTS = Path(__file__).parent / "data" / "grbl-1.1h-transcripts.txt"
SESSIONS = replay.parse_transcript(TRANSCRIPTS)
_n = iter(range(10 ** 6))


def _pair(session: str, sent: bytes, nth: int = 0) -> tuple[bytes, bytes]:
    """The nth recorded exchange of `sent` in a transcript session (verbatim firmware bytes)."""
    hits = [p for p in SESSIONS[session] if p[0] == sent]
    return hits[nth]


def _port(pairs, greeting=b"", timeout_s=0.5):
    name = f"r{next(_n)}"
    script = replay.install(name, pairs, greeting)
    return script, SerialLink(f"replay://{name}", "dispenser", timeout_s=timeout_s)


def test_transcripts_parse():
    assert set(SESSIONS) == {"grbl_transcript", "grbl_transcript2", "grbl_transcript3"}
    assert len(SESSIONS["grbl_transcript"]) > 40


def test_grbl_connect_on_real_firmware_bytes_after_a_reset_in_motion():
    """Transcript 1: 0x18 during a move answers ALARM:3 + banner + unlock message; the driver reads
    $$ to learn whether homing is on (it is off: $22=0), unlocks with $X, re-sends its preamble and
    reads $I and $$ exactly as the firmware answered, then one status report (the MPos the plunger
    position is counted from)."""
    t1 = "grbl_transcript"
    pairs = [_pair(t1, b"\x18", 0), _pair(t1, b"$$\n"), _pair(t1, b"$X\n", 0), _pair(t1, b"G21 G91\n"),
             _pair(t1, b"$I\n"), _pair(t1, b"$$\n"), _pair(t1, b"?", 0)]
    script, link = _port(pairs)
    d = GrblDispenser(link, SyringeConfig()).connect()
    assert script.done, script.remaining()
    assert d.firmware == "[VER:1.1h.20190830:]" and d.settings[130] == 200.0 and d.settings[10] == 1.0
    assert not d.needs_homing and d.state == "Idle"
    assert d.origin_z_mm == 0.0 and d.position_mm == 0.0


def test_grbl_status_reports_of_the_real_firmware():
    t1, t2 = "grbl_transcript", "grbl_transcript2"
    pairs = [p for p in SESSIONS[t1] if p[0] == b"?" and p[1]][:4] + \
            [p for p in SESSIONS[t2] if p[0] == b"?" and b"Bf:" in p[1]][:2]
    script, link = _port(pairs)
    d = GrblDispenser(link.open())
    states = [d.status() for _ in pairs]
    assert script.done
    assert [s.state for s in states[:4]] == ["Idle", "Run", "Hold:0", "Hold:0"]
    assert states[1].z_mm == pytest.approx(0.54) and states[1].feed_mm_min == 60
    assert states[0].pins == "PXYZRHS"  # the host simulator reports every input as active
    assert states[5].state == "Run" and states[5].z_mm == pytest.approx(0.8)


def test_grbl_wpos_reports_use_the_wco():
    """$10=0: WPos plus the WCO field (format of the real reports, offset changed) gives MPos."""
    pairs = [(b"?", b"<Idle|WPos:0.000,0.000,-2.000|FS:0,0|Pn:PXYZRHS|WCO:0.000,0.000,2.000>\r\n"),
             (b"?", b"<Run|WPos:0.000,0.000,-1.460|FS:60,0|Pn:PXYZRHS|Ov:100,100,100>\r\n")]
    script, link = _port(pairs)
    d = GrblDispenser(link.open())
    assert d.status().z_mm == pytest.approx(0.0)
    assert d.status().z_mm == pytest.approx(0.54)


def test_grbl_errors_of_the_real_firmware_are_explained():
    t2 = "grbl_transcript2"
    pairs = [_pair(t2, b"$100=abc\n"), _pair(t2, b"X1 X2\n"), _pair(t2, b"G1 X1 F0\n")]
    script, link = _port(pairs)
    d = GrblDispenser(link.open())
    with pytest.raises(GrblError, match=r"error:2 \(numeric value format"):
        d.command("$100=abc")
    with pytest.raises(GrblError, match=r"error:25 \(a G-code word was repeated"):
        d.command("X1 X2")
    with pytest.raises(GrblError, match=r"error:22 \(feed rate"):
        d.command("G1 X1 F0")
    assert script.done


def test_grbl_alarm2_waits_out_the_500ms_window_then_needs_the_banner():
    """Transcript 2: G0 past the soft limit -> ALARM:2; the reset must come >= 0.5 s later and is
    answered 'ok' + banner + unlock message (homing was enabled there: the lock is kept)."""
    t2 = "grbl_transcript2"
    pairs = [_pair(t2, b"G90 G0 X5\n"), _pair(t2, b"\x18", 2)]
    assert pairs[1][1].startswith(b"ok\r\n\r\nGrbl 1.1h")
    script, link = _port(pairs)
    d = GrblDispenser(link.open())
    d.settings = {22: 1.0, 20: 1.0}
    with pytest.raises(GrblError, match=r"ALARM:2 .*soft limit.*controller reset; homing needed"):
        d.command("G90 G0 X5")
    assert script.done
    assert script.sent_at[1] - script.sent_at[0] >= 0.5  # outside report_alarm_message's delay
    assert d.needs_homing and d.state == "Alarm"


def test_grbl_alarm_without_banner_raises():
    """The same alarm, but every reset goes unanswered: the driver resets `reset_attempts` times,
    then says the controller stayed silent (the alarm already stopped motion) and how to recover."""
    t2 = "grbl_transcript2"
    script, link = _port([_pair(t2, b"G90 G0 X5\n")] + [(b"\x18", b"")] * 3)
    d = GrblDispenser(link.open(), reset_attempts=3, banner_wait_s=0.2)
    with pytest.raises(GrblError, match=r"did not come back after a soft reset \(.*stayed silent after ALARM:2: no "
                                        r"GRBL banner after 3 soft resets.*labkit rig home / labkit rig unlock") as exc:
        d.command("G90 G0 X5")
    assert script.done  # three resets, no more
    assert "may still be moving" not in str(exc.value)


def test_grbl_homing_disabled_and_jog_limit_bytes():
    t1, t2 = "grbl_transcript", "grbl_transcript2"
    script, link = _port([_pair(t1, b"$H\n"), _pair(t2, b"$J=G90 X5 F100\n")])
    d = GrblDispenser(link.open())
    with pytest.raises(GrblError, match=r"error:5 \(homing cycle is not enabled"):
        d.command("$H")
    with pytest.raises(GrblError, match=r"error:15 \(jog target exceeds machine travel"):
        d.command("$J=G90 X5 F100")


def test_replay_refuses_bytes_the_recording_does_not_have():
    script, link = _port([(b"$I\n", b"ok\r\n")])
    d = GrblDispenser(link.open())
    with pytest.raises(replay.ReplayMismatch, match=r"expected the host to send b'\$I\\n', it sent b'\$\$\\n'"):
        d.command("$$")


# ------------------------------------------------------------------ BNC 575 manual examples
def test_pulse_generator_against_the_bnc575_manual_examples():
    """Section 'SCPI command format' of the BNC 575 manual: commands answered ok<cr><lf>, queries
    ':PULSE1:STATE?' -> '1', ':PULSE1:WIDT?' -> '0.000120000', ':PULSE1:POL?' -> 'NORM'."""
    pairs = [(b"*IDN?\r\n", b"BNC,575-4,31234,2.4.1-1.1.4\r\n"),
             (b":PULSE1:STATE ON\r\n", b"ok\r\n"), (b":PULSE1:WIDT 0.000120\r\n", b"ok\r\n"),
             (b":PULSE1:STATE?\r\n", b"1\r\n"), (b":PULSE1:WIDT?\r\n", b"0.000120000\r\n"),
             (b":PULSE1:POL?\r\n", b"NORM\r\n"), (b":PULSE1:WIDT 1e-12\r\n", b"?9\r\n")]
    name = f"b{next(_n)}"
    script = replay.install(name, pairs)
    g = PulseGenerator(SerialLink(f"replay://{name}", "pulse generator", timeout_s=0.5)).connect()
    g.set(":PULSE1:STATE", "ON")
    g.set(":PULSE1:WIDT", "0.000120")
    assert g.query(":PULSE1:STATE") == "1"
    assert float(g.query(":PULSE1:WIDT")) == pytest.approx(120e-6)
    assert g.query(":PULSE1:POL") == "NORM"
    with pytest.raises(DeviceError, match=r"\?9 \(value out of bounds\)"):
        g.set(":PULSE1:WIDT", "1e-12")
    assert script.done


# ------------------------------------------------------------------ NE-1000 manual examples
def test_ne1000_against_the_manuals_packets():
    """NE-1000 manual 10.2: basic responses <STX><address><status>[data]<ETX>; the safe-mode
    packet that returns to basic mode is (0x2)(0x8)SAF0(0x55)(0x43)(0x3)."""
    pairs = [(b"0VER\r", b"\x0200SNE1000V3.934\x03"), (b"0DIA 4.61\r", b"\x0200S\x03"),
             (b"0DIA\r", b"\x0200S4.610\x03"), (b"0RAT 9999UM\r", b"\x0200S?OOR\x03")]
    name = f"n{next(_n)}"
    script = replay.install(name, pairs)
    p = NE1000Pump(SerialLink(f"replay://{name}", "pump", 9600, 0.5)).connect()
    assert p.version == "NE1000V3.934"
    assert p.send("DIA").data == "4.610"
    with pytest.raises(DeviceError, match=r"\?OOR \(value out of range\)"):
        p.send("RAT 9999UM")
    assert script.done
    from labkit.hardware.ne1000 import safe_packet
    assert safe_packet(b"SAF0") == b"\x02\x08SAF0\x55\x43\x03"


def test_in_process_port_handlers_must_provide_their_hooks():
    """The shared base of the sim:// and replay:// handlers cannot be used without its three hooks."""
    from simulators.urlhandler._port import InProcessPort

    class Half(InProcessPort):
        def _pending(self):
            return 0

    with pytest.raises(TypeError, match="Half must implement _give, _take"):
        Half()
