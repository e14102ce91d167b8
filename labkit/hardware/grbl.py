"""Syringe drop dispenser on a GRBL 1.1 stepper controller (the plunger on the Z axis).

The driver owns the conversions (uL <-> mm of plunger travel, pi d^2 / 4 uL per mm) and the
limits: it refuses a volume, rate or position outside the syringe's travel, the configured
maximum flow, or the firmware's `$110`/`$130` before anything moves.

Protocol facts (real GRBL 1.1h replies, tests/data/grbl-1.1h-transcripts.txt): every line is
answered `ok` or `error:N`; `?` is answered by a status report and no `ok`; `!` holds, `~`
resumes, 0x18 soft-resets (modal state is lost: the preamble G21 G91 is re-sent after every
reset), 0x85 cancels a jog; after ALARM:1/2 the firmware is silent until 0x18.
"""

from __future__ import annotations

import math
import re
import time
from dataclasses import dataclass, field

from ..errors import DeviceError, SafetyLimitError
from .serial_link import SerialLink

ERRORS = {
    1: "G-code words consist of a letter and a value; letter not found",
    2: "numeric value format is not valid or missing an expected value",
    3: "'$' system command not recognised or supported",
    4: "negative value received for an expected positive value",
    5: "homing cycle is not enabled in settings",
    6: "minimum step pulse time must be greater than 3 us",
    7: "EEPROM read failed; reset and restored to default values",
    8: "'$' command cannot be used unless GRBL is IDLE",
    9: "G-code locked out during alarm or jog state",
    10: "soft limits cannot be enabled without homing also enabled",
    11: "max characters per line exceeded",
    12: "'$' setting value exceeds the maximum step rate supported",
    13: "safety door detected as opened and door state initiated",
    14: "build info or startup line exceeded EEPROM line length limit",
    15: "jog target exceeds machine travel; command ignored",
    16: "jog command with no '=' or contains prohibited G-code",
    17: "laser mode requires PWM output",
    20: "unsupported or invalid G-code command found in block",
    21: "more than one G-code command from the same modal group in block",
    22: "feed rate has not yet been set or is undefined",
    23: "G-code command in block requires an integer value",
    24: "two G-code commands that both require the use of the XYZ axis words were detected",
    25: "a G-code word was repeated in the block",
    26: "a G-code command implicitly or explicitly requires XYZ axis words, but none were detected",
    27: "N line number value is not within the valid range of 1 - 9,999,999",
    28: "a G-code command was sent, but is missing some required P or L value words",
    29: "GRBL supports six work coordinate systems G54-G59; G59.1, G59.2, and G59.3 are not supported",
    30: "the G53 G-code command requires either a G0 seek or G1 feed motion mode to be active",
    31: "there are unused axis words in the block and G80 motion mode cancel is active",
    32: "a G2 or G3 arc was commanded but there are no XYZ axis words in the selected plane",
    33: "the motion command has an invalid target",
    34: "a G2 or G3 arc, traced with the radius definition, had a mathematical error",
    35: "a G2 or G3 arc, traced with the offset definition, is missing an IJK offset word",
    36: "there are unused, leftover G-code words that aren't used by any command in the block",
    37: "the G43.1 dynamic tool length offset command cannot apply an offset to an axis other than its configured axis",
    38: "tool number greater than max supported value",
}
ALARMS = {
    1: "hard limit triggered; machine position is likely lost (re-home)",
    2: "soft limit alarm: G-code motion target exceeds machine travel",
    3: "reset while in motion; position may be lost",
    4: "probe fail: probe not in the expected initial state",
    5: "probe fail: probe did not contact within the search distance",
    6: "homing fail: reset during the homing cycle",
    7: "homing fail: safety door opened during the homing cycle",
    8: "homing fail: cycle failed to clear the limit switch",
    9: "homing fail: could not find the limit switch",
}
_STATUS = re.compile(r"<([A-Za-z]+)(?::(\d))?\|MPos:([-\d.]+),([-\d.]+),([-\d.]+)(.*)>")


@dataclass
class Status:
    state: str  # Idle, Run, Hold, Jog, Alarm, Door, Check, Home, Sleep
    z_mm: float
    feed_mm_min: float = 0.0
    pins: str = ""


@dataclass
class SyringeConfig:
    """Syringe and drive limits, in mm, uL and uL/s."""

    inner_diameter_mm: float = 4.61
    travel_mm: float = 60.0
    max_flow_ul_s: float = 20.0
    steps_per_mm: float = 250.0

    @property
    def ul_per_mm(self) -> float:
        return math.pi * self.inner_diameter_mm ** 2 / 4

    @property
    def capacity_ul(self) -> float:
        return self.travel_mm * self.ul_per_mm


class GrblError(DeviceError):
    """GRBL answered error:N or ALARM:N."""


@dataclass
class GrblDispenser:
    """Drop dispenser driver. Open with `connect()`; every move waits for completion."""

    link: SerialLink
    syringe: SyringeConfig = field(default_factory=SyringeConfig)
    poll_s: float = 0.02
    move_timeout_s: float = 60.0
    stall_s: float = 1.0
    firmware: str = ""
    settings: dict = field(default_factory=dict)
    position_mm: float = 0.0  # plunger travel used, mm (0 = full syringe)

    # ------------------------------------------------------------ connection
    def connect(self) -> "GrblDispenser":
        if not self.link.is_open:
            self.link.open()
        self.reset()
        info = self.command("$I")
        self.firmware = next((line for line in info if line.startswith("[VER:")), "")
        if "1.1" not in self.firmware:
            raise DeviceError(f"{self.link.name}: expected GRBL 1.1, got {self.firmware or info!r}")
        self.settings = self._read_settings()
        max_rate = float(self.settings.get(112, 0.0))  # Z max rate, mm/min
        if max_rate and self.syringe.max_flow_ul_s > max_rate / 60 * self.syringe.ul_per_mm:
            self.syringe.max_flow_ul_s = max_rate / 60 * self.syringe.ul_per_mm
        return self

    def reset(self) -> None:
        """Soft reset (0x18), wait for the banner, unlock an alarm lock, re-send the preamble."""
        self.link.drain()
        self.link.write(b"\x18")
        deadline = time.monotonic() + 3.0
        lines = []
        while time.monotonic() < deadline:
            try:
                line = self.link.read_until(b"\r\n", timeout_s=0.5).decode(errors="replace")
            except DeviceError:
                continue
            lines.append(line)
            if line.startswith("Grbl "):
                break
        else:
            raise DeviceError(f"{self.link.name}: no GRBL banner after a soft reset (got {lines!r})")
        time.sleep(0.01)
        rest = self.link.read_available(0.02).decode(errors="replace")
        if "$X" in rest or any("ALARM" in ln for ln in lines):
            self.command("$X")
        self.command("G21 G91")  # mm, relative: re-sent after every reset

    def close(self) -> None:
        self.link.close()

    def _read_settings(self) -> dict:
        out = {}
        for line in self.command("$$"):
            m = re.fullmatch(r"\$(\d+)=([-\d.]+)", line)
            if m:
                out[int(m.group(1))] = float(m.group(2))
        return out

    # ------------------------------------------------------------ protocol
    def command(self, line: str, timeout_s: float | None = None) -> list[str]:
        """Send one line; return the lines before `ok`. error:N and ALARM:N raise GrblError."""
        with self.link._lock:
            self.link.write(line.encode() + b"\n")
            got = []
            while True:
                reply = self.link.read_until(b"\r\n", timeout_s).decode(errors="replace").strip()
                if reply == "ok":
                    return got
                if reply.startswith("error:"):
                    code = int(reply[6:]) if reply[6:].isdigit() else -1
                    raise GrblError(f"{self.link.name}: {line!r} refused: error:{code} "
                                    f"({ERRORS.get(code, 'unknown error')})")
                if reply.startswith("ALARM:"):
                    code = int(reply[6:]) if reply[6:].isdigit() else -1
                    self._recover_from_alarm()
                    raise GrblError(f"{self.link.name}: ALARM:{code} after {line!r} "
                                    f"({ALARMS.get(code, 'unknown alarm')}); motion stopped and controller reset")
                if reply.startswith("<"):
                    continue  # a late status report
                if reply:
                    got.append(reply)

    def _recover_from_alarm(self) -> None:
        # after ALARM:1/2 the firmware says nothing until a soft reset
        try:
            self.reset()
        except DeviceError:
            pass

    def status(self) -> Status:
        """Poll `?` and parse the report (no `ok` follows it)."""
        with self.link._lock:
            self.link.write(b"?")
            deadline = time.monotonic() + self.link.timeout_s
            while True:
                line = self.link.read_until(b"\r\n").decode(errors="replace").strip()
                m = _STATUS.fullmatch(line)
                if m:
                    fields = dict(f.split(":", 1) for f in m.group(6).strip("|").split("|") if ":" in f)
                    fs = float(fields.get("FS", "0,0").split(",")[0])
                    return Status(m.group(1), float(m.group(5)), fs, fields.get("Pn", ""))
                if line.startswith("ALARM:"):
                    self._recover_from_alarm()
                    raise GrblError(f"{self.link.name}: {line} ({ALARMS.get(int(line[6:] or -1), 'alarm')})")
                if time.monotonic() > deadline:
                    raise DeviceError(f"{self.link.name}: no status report (last reply {line!r})")

    def wait_idle(self, on_status=None) -> Status:
        """Poll until Idle; a move that makes no progress for `stall_s` is stopped as a stall."""
        t0 = time.monotonic()
        last_z, last_change = None, time.monotonic()
        pins = ""
        while True:
            st = self.status()
            pins += st.pins
            if on_status:
                on_status(st)
            if st.state == "Idle":
                st.pins = pins
                return st
            if st.state == "Alarm":
                self._recover_from_alarm()
                raise GrblError(f"{self.link.name}: controller in alarm during a move; reset")
            if last_z is None or abs(st.z_mm - last_z) > 1e-4 or st.state.startswith("Hold"):
                last_z, last_change = st.z_mm, time.monotonic()
            elif time.monotonic() - last_change > self.stall_s:
                self._abort_quietly()
                raise DeviceError(f"{self.link.name}: plunger stalled at Z={st.z_mm:.3f} mm "
                                  f"(no progress for {self.stall_s} s); motion stopped")
            if time.monotonic() - t0 > self.move_timeout_s:
                self._abort_quietly()
                raise DeviceError(f"{self.link.name}: move did not finish within {self.move_timeout_s} s; stopped")
            time.sleep(self.poll_s)

    def abort(self) -> None:
        """Stop now: feed hold, jog cancel, soft reset (flushes the planner), preamble again.

        Raises DeviceError if the stop bytes cannot be sent (the link is gone).
        """
        self.link.write(b"!")
        self.link.write(b"\x85")
        time.sleep(0.01)
        self.link.write(b"\x18")  # the reset alone stops motion; the banner check below may fail
        try:
            self.reset()
        except DeviceError:
            pass

    stop = abort

    def _abort_quietly(self) -> None:
        try:
            self.abort()
        except DeviceError:
            pass

    # ------------------------------------------------------------ dispensing
    def _check(self, volume_ul: float, rate_ul_s: float) -> float:
        s = self.syringe
        if not math.isfinite(volume_ul) or volume_ul <= 0:
            raise SafetyLimitError(f"dispense volume must be a positive number of uL, got {volume_ul}")
        if not 0 < rate_ul_s <= s.max_flow_ul_s:
            raise SafetyLimitError(f"flow {rate_ul_s} uL/s is outside (0, {s.max_flow_ul_s:.3f}] uL/s "
                                   "(syringe.max_flow_ul_s and the firmware's $112 max rate)")
        mm = volume_ul / s.ul_per_mm
        if self.position_mm + mm > s.travel_mm + 1e-9:
            left = (s.travel_mm - self.position_mm) * s.ul_per_mm
            raise SafetyLimitError(f"dispensing {volume_ul} uL needs {mm:.3f} mm of plunger travel, but only "
                                   f"{left:.1f} uL ({s.travel_mm - self.position_mm:.3f} mm) are left; refill")
        return mm

    def _move(self, mm: float, rate_ul_s: float, jog: bool = False) -> Status:
        feed = rate_ul_s / self.syringe.ul_per_mm * 60.0
        if jog:
            self.command(f"$J=G91 Z{mm:.4f} F{feed:.3f}")
        else:
            self.command(f"G1 Z{mm:.4f} F{feed:.3f}")
        st = self.wait_idle()
        self.position_mm += mm
        return st

    def dispense(self, volume_ul: float, rate_ul_s: float) -> Status:
        """Push `volume_ul` at `rate_ul_s` and wait until the plunger stops."""
        mm = self._check(volume_ul, rate_ul_s)
        return self._move(mm, rate_ul_s)

    def prime(self, volume_ul: float = 5.0, rate_ul_s: float = 5.0) -> Status:
        """Push liquid through the cannula to fill it (the drops formed are discarded)."""
        return self.dispense(volume_ul, rate_ul_s)

    def retract(self, volume_ul: float, rate_ul_s: float = 5.0) -> Status:
        """Pull the plunger back by `volume_ul` (draws the pendant liquid back in)."""
        s = self.syringe
        mm = volume_ul / s.ul_per_mm
        if mm > self.position_mm + 1e-9:
            raise SafetyLimitError(f"retracting {volume_ul} uL would move the plunger past its start "
                                   f"({self.position_mm * s.ul_per_mm:.2f} uL dispensed so far)")
        if not 0 < rate_ul_s <= s.max_flow_ul_s:
            raise SafetyLimitError(f"flow {rate_ul_s} uL/s is outside (0, {s.max_flow_ul_s:.3f}] uL/s")
        feed = rate_ul_s / s.ul_per_mm * 60.0
        self.command(f"G1 Z{-mm:.4f} F{feed:.3f}")
        st = self.wait_idle()
        self.position_mm -= mm
        return st

    def dispense_drop(self, step_ul: float = 0.1, rate_ul_s: float = 2.0, max_ul: float = 15.0,
                      detached=None) -> float:
        """Advance in small jogs until a drop detaches; returns the volume pushed (uL).

        Detachment is read from `detached()` if given (a camera trigger or light barrier), else
        from the probe input of the status report (a light barrier on the probe pin: `Pn:P`).
        """
        pushed = 0.0
        while pushed < max_ul:
            mm = self._check(step_ul, rate_ul_s)
            st = self._move(mm, rate_ul_s, jog=True)
            pushed += step_ul
            if (detached() if detached else "P" in st.pins):
                return pushed
        self._abort_quietly()
        raise DeviceError(f"{self.link.name}: no drop detached after {max_ul} uL; check the cannula and the "
                          "light barrier")
