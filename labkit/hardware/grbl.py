"""Syringe drop dispenser on a GRBL 1.1 stepper controller (the plunger on the Z axis).

The driver owns the conversions (uL <-> mm of plunger travel, pi d^2 / 4 uL per mm) and the
limits: it refuses a volume, rate or position outside the syringe's travel, the configured
maximum flow, or the firmware's `$110`/`$130` before anything moves.

Protocol facts (real GRBL 1.1h replies, tests/data/grbl-1.1h-transcripts.txt): every line is
answered `ok` or `error:N`; `?` is answered by a status report and no `ok`; `!` holds, `~`
resumes, 0x18 soft-resets (modal state is lost: the preamble G21 G91 is re-sent after every
reset), 0x85 cancels a jog; after ALARM:1/2 the firmware is silent until 0x18.

What the real firmware needs from a driver (issue 15):
- status reports are in MPos or WPos after `$10`; WPos is turned into machine position with the
  last `WCO:` (read from `$#` at connect, updated whenever a report carries it);
- a move is done when the `ok` of a `G4 P0` dwell sent after it arrives (the planner is then
  empty); a `?` right after `ok` may still say Idle before the move starts;
- with `$22=1` the controller starts in Alarm: reported as such (`needs_homing`), never unlocked
  silently; `home()` runs `$H` with a timeout long enough for the cycle;
- with `$20=1` machine space is [-$13x, 0]: the plunger is pushed away from the home switch and
  every target is checked against `$132` before anything moves;
- after ALARM:N the firmware discards a reset for 500 ms: the driver waits that out, resets and
  requires the banner, else raises;
- `$13=1` (inches) and a `$102` that disagrees with the rig file are refused at connect;
- `stop()` from another thread writes the real-time bytes at once and lets the thread that
  owns the replies (a move in progress) do the reset, so two readers never race.
"""

from __future__ import annotations

import math
import re
import threading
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
_STATUS = re.compile(r"<([A-Za-z]+)(?::(\d))?\|(MPos|WPos):([-\d.]+),([-\d.]+),([-\d.]+)(.*)>")
ALARM_WINDOW_S = 0.5  # report_alarm_message's delay: a reset sent sooner is discarded


@dataclass
class Status:
    state: str  # Idle, Run, Hold:0/Hold:1, Jog, Alarm, Door:n, Check, Home, Sleep
    z_mm: float  # machine Z (MPos), mm
    feed_mm_min: float = 0.0
    pins: str = ""
    t: float = 0.0  # time.time() of the report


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


class StopRequested(DeviceError):
    """A move was cut short by `stop()` from another thread."""


def _code(text: str) -> int:
    return int(text) if text.isdigit() else -1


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
    state: str = ""  # controller state after connect/reset/home
    needs_homing: bool = False
    wco: tuple = (0.0, 0.0, 0.0)  # work coordinate offset, mm (MPos = WPos + WCO)
    _stop_req: threading.Event = field(default_factory=threading.Event, repr=False)
    _stop_done: threading.Event = field(default_factory=threading.Event, repr=False)
    _stop_error: str | None = field(default=None, repr=False)
    _preamble_due: bool = field(default=False, repr=False)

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
        self._check_settings()
        if not int(self.settings.get(10, 1)) & 1:
            self._read_wco()
        max_rate = float(self.settings.get(112, 0.0))  # Z max rate, mm/min
        if max_rate and self.syringe.max_flow_ul_s > max_rate / 60 * self.syringe.ul_per_mm:
            self.syringe.max_flow_ul_s = max_rate / 60 * self.syringe.ul_per_mm
        return self

    def _check_settings(self) -> None:
        st = self.settings
        if int(st.get(13, 0)):
            raise DeviceError(f"{self.link.name}: $13=1 makes GRBL report inches; labkit works in mm "
                              "(send $13=0 to the controller)")
        spm = st.get(102)
        if spm is not None and abs(spm - self.syringe.steps_per_mm) > 1e-6 * max(1.0, spm):
            raise DeviceError(f"{self.link.name}: the controller's $102 = {spm:g} steps/mm disagrees with the rig "
                              f"file's dispenser.syringe.steps_per_mm = {self.syringe.steps_per_mm:g}; volumes would "
                              "be wrong (fix one of them)")

    @property
    def homing(self) -> bool:
        return bool(int(self.settings.get(22, 0)))

    @property
    def soft_limits(self) -> bool:
        return bool(int(self.settings.get(20, 0)))

    @property
    def push_sign(self) -> int:
        """+1 if +Z pushes the plunger in. With homing on, pushing moves away from the home switch
        (which sits at the plunger's retracted end): -Z unless $23 inverts Z's homing direction."""
        if not self.homing:
            return 1
        return 1 if int(self.settings.get(23, 0)) & 4 else -1

    def _read_wco(self) -> None:
        g54 = g92 = (0.0, 0.0, 0.0)
        tlo = 0.0
        for line in self.command("$#"):
            m = re.fullmatch(r"\[(G54|G92):([-\d.]+),([-\d.]+),([-\d.]+)\]", line)
            if m:
                v = tuple(float(m.group(i)) for i in (2, 3, 4))
                g54, g92 = (v, g92) if m.group(1) == "G54" else (g54, v)
            m = re.fullmatch(r"\[TLO:([-\d.]+)\]", line)
            if m:
                tlo = float(m.group(1))
        self.wco = (g54[0] + g92[0], g54[1] + g92[1], g54[2] + g92[2] + tlo)

    def reset(self, alarm_at: float | None = None, preamble: bool = True) -> None:
        """Soft reset (0x18) and require the banner; re-send the preamble unless homing is needed.

        `alarm_at` (time.monotonic() when an ALARM line arrived): wait out the firmware's 500 ms
        window first, in which a reset is discarded. An alarm lock left after the reset is
        unlocked with $X only when homing is off (position known); with `$22=1` it stays, and
        `needs_homing` says so.
        """
        with self.link.transaction():
            if alarm_at is not None:
                time.sleep(max(0.0, alarm_at + ALARM_WINDOW_S + 0.05 - time.monotonic()))
            self.link.drain()
            self.link.write(b"\x18")
            deadline = time.monotonic() + 3.0  # the banner comes ~1 s after a reset in motion
            lines = []
            while time.monotonic() < deadline:
                try:
                    line = self.link.read_until(b"\r\n", timeout_s=0.3).decode(errors="replace")
                except DeviceError as exc:
                    partial = getattr(exc, "partial", b"")
                    if partial:
                        lines.append(partial.decode(errors="replace"))
                        if b"Grbl " in partial:  # the banner arrived, only its line end is missing
                            break
                    continue
                lines.append(line)
                if line.startswith("Grbl "):
                    break
            else:
                raise DeviceError(f"{self.link.name}: no GRBL banner within 3 s of a soft reset (got {lines[-4:]!r}); "
                                  "the controller may still be moving: switch its power off")
            rest = self.link.read_available(0.03).decode(errors="replace")
            locked = "'$X' to unlock" in rest or any(ln.startswith("ALARM") for ln in lines)
            if locked and not self.settings:
                self.settings = self._read_settings()  # is homing on? ($$ answers in Alarm too)
            if locked and self.homing:
                self.needs_homing = True
                self.state = "Alarm"
                return
            self.state = "Idle"
            self._preamble_due = True
            if locked:
                self.command("$X")
            if preamble:
                self._preamble()

    def _preamble(self) -> None:
        self.command("G21 G91")  # mm, relative: re-sent after every reset
        self._preamble_due = False

    def home(self, timeout_s: float | None = None) -> Status:
        """Run the homing cycle ($H) and wait for its ok; the plunger ends at MPos = -$27."""
        if not self.homing:
            raise DeviceError(f"{self.link.name}: homing is disabled on the controller ($22=0)")
        if timeout_s is None:  # seek 1.5 x the longest travel at $25, pull off, margin
            travel = max(float(self.settings.get(130 + i, 200.0)) for i in range(3))
            timeout_s = 1.5 * travel / max(float(self.settings.get(25, 500.0)) / 60, 1e-3) * 2 + 5.0
        self.command("$H", timeout_s=timeout_s)
        self.needs_homing = False
        self.state = "Idle"
        self._preamble()
        self.position_mm = 0.0
        return self.status()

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
        with self.link.transaction():
            self.link.write(line.encode() + b"\n")
            got = []
            total = self.link.timeout_s if timeout_s is None else timeout_s
            deadline = time.monotonic() + total
            while True:
                try:  # read in slices so that a long wait ($H) still sees a stop() request
                    raw = self.link.read_until(b"\r\n", min(self.link.timeout_s, total))
                except DeviceError as exc:
                    if "no reply" not in str(exc):
                        raise
                    if time.monotonic() < deadline - 1e-3:
                        self._check_stop()
                        continue
                    raise DeviceError(f"{self.link.name}: no reply within {total:g} s (to {line!r})") from None
                reply = raw.decode(errors="replace").strip()
                if reply == "ok":
                    return got
                if reply.startswith("error:"):
                    code = _code(reply[6:])
                    raise GrblError(f"{self.link.name}: {line!r} refused: error:{code} "
                                    f"({ERRORS.get(code, 'unknown error')})")
                if reply.startswith("ALARM:"):
                    self._raise_alarm(reply, f"after {line!r}")
                if reply.startswith("<"):
                    self._status_line(reply)  # a late status report (keeps the WCO current)
                    continue
                if reply:
                    got.append(reply)

    def _raise_alarm(self, reply: str, where: str) -> None:
        """An ALARM line arrived: wait out the 500 ms window, reset (banner required), raise."""
        at = time.monotonic()
        code = _code(reply[6:])
        what = f"{self.link.name}: {reply} {where} ({ALARMS.get(code, 'unknown alarm')})"
        try:
            self.reset(alarm_at=at)
        except DeviceError as exc:
            raise GrblError(f"{what}; the controller did not come back after a soft reset ({exc})") from None
        extra = "; homing needed before the next move" if self.needs_homing else ""
        raise GrblError(f"{what}; motion stopped and controller reset{extra}")

    def _status_line(self, line: str) -> Status | None:
        m = _STATUS.fullmatch(line)
        if not m:
            return None
        fields = dict(f.split(":", 1) for f in m.group(7).strip("|").split("|") if ":" in f)
        if "WCO" in fields:
            self.wco = tuple(float(v) for v in fields["WCO"].split(","))
        z = float(m.group(6))
        if m.group(3) == "WPos":
            z += self.wco[2]
        fs = float(fields.get("FS", "0,0").split(",")[0])
        state = m.group(1) + (f":{m.group(2)}" if m.group(2) else "")
        return Status(state, z, fs, fields.get("Pn", ""), time.time())

    def status(self, timeout_s: float | None = None) -> Status:
        """Poll `?` and parse the report (no `ok` follows it)."""
        with self.link.transaction():
            self.link.write(b"?")
            deadline = time.monotonic() + (self.link.timeout_s if timeout_s is None else timeout_s)
            while True:
                line = self.link.read_until(b"\r\n", timeout_s).decode(errors="replace").strip()
                st = self._status_line(line)
                if st:
                    return st
                if line.startswith("ALARM:"):
                    self._raise_alarm(line, "during a status poll")
                if time.monotonic() > deadline:
                    raise DeviceError(f"{self.link.name}: no status report (last reply {line!r})")

    def wait_idle(self, on_status=None) -> Status:
        """Wait until every move sent so far is done: send `G4 P0` and poll `?` until its `ok`.

        The dwell's ok is GRBL's own "all earlier motion finished"; a `?` Idle alone is not
        trusted (right after `ok` it can precede the move's start). A move that makes no progress
        for `stall_s` is stopped as a stall; a `stop()` from another thread ends it too.
        """
        with self.link.transaction():
            self.link.write(b"G4 P0\n")
            t0 = time.monotonic()
            last_z, last_change = None, time.monotonic()
            pins, done, st = "", False, None
            while True:
                self._check_stop()
                self.link.write(b"?")
                while True:  # read up to and including the status report for this `?`
                    line = self.link.read_until(b"\r\n").decode(errors="replace").strip()
                    if line == "ok":
                        done = True
                        continue
                    if line.startswith("error:"):
                        code = _code(line[6:])
                        raise GrblError(f"{self.link.name}: dwell refused: error:{code} ({ERRORS.get(code, '')})")
                    if line.startswith("ALARM:"):
                        self._raise_alarm(line, "during a move")
                    st = self._status_line(line)
                    if st:
                        break
                pins += st.pins
                if on_status:
                    on_status(st)
                if done:
                    st.pins = pins
                    return st
                if st.state == "Alarm":
                    self._raise_alarm("ALARM:?", "(controller in Alarm during a move)")
                if last_z is None or abs(st.z_mm - last_z) > 1e-4 or st.state.startswith("Hold"):
                    last_z, last_change = st.z_mm, time.monotonic()
                elif time.monotonic() - last_change > self.stall_s:
                    self._stop_and_reset()
                    raise DeviceError(f"{self.link.name}: plunger stalled at Z={st.z_mm:.3f} mm "
                                      f"(no progress for {self.stall_s} s); motion stopped")
                if time.monotonic() - t0 > self.move_timeout_s:
                    self._stop_and_reset()
                    raise DeviceError(f"{self.link.name}: move did not finish within {self.move_timeout_s} s; stopped")
                time.sleep(self.poll_s)

    def _check_stop(self) -> None:
        """In the thread that owns the replies: carry out a stop() asked for by another thread."""
        if not self._stop_req.is_set():
            return
        try:
            self._stop_and_reset()
            self._stop_error = None
        except DeviceError as exc:
            self._stop_error = str(exc)
        finally:
            self._stop_req.clear()
            self._stop_done.set()
        raise StopRequested(f"{self.link.name}: move stopped on request"
                            + (f" ({self._stop_error})" if self._stop_error else ""))

    def _stop_and_reset(self) -> None:
        """Feed hold, jog cancel, wait (<= 1 s) for the hold to complete, soft reset + banner.

        A reset in a completed hold leaves the firmware Idle with its position; a reset while
        still moving gives ALARM:3.
        """
        with self.link.transaction():
            self.link.write(b"!")
            self.link.write(b"\x85")
            t_end = time.monotonic() + 1.0
            while time.monotonic() < t_end:
                try:
                    self.link.write(b"?")
                    line = self.link.read_until(b"\r\n", timeout_s=0.2).decode(errors="replace").strip()
                except DeviceError as exc:
                    if "connection lost" in str(exc):
                        raise
                    continue
                st = self._status_line(line)
                if st and st.state in ("Hold:0", "Idle", "Alarm", "Door:0", "Check"):
                    break
                time.sleep(0.01)
            self.reset(preamble=False)  # the banner confirms the stop; G21 G91 goes before the next move

    def abort(self) -> None:
        """Stop now: feed hold, jog cancel, soft reset (flushes the planner), preamble again.

        Safe from any thread: the real-time bytes go out at once under the link's write lock;
        if another thread is in a move (it owns the replies), that thread does the reset and
        this call waits for it. Raises DeviceError if the stop cannot be confirmed.
        """
        self.link.write(b"!")
        self.link.write(b"\x85")
        if self.link.try_transaction():
            try:
                self._stop_and_reset()
            finally:
                self.link.end_transaction()
            return
        self._stop_done.clear()
        self._stop_req.set()
        deadline = time.monotonic() + 8.0
        while time.monotonic() < deadline:
            if self._stop_done.wait(0.02):
                if self._stop_error:
                    raise DeviceError(self._stop_error)
                return
            if self.link.try_transaction():  # the other reader finished without seeing the request
                try:
                    self._stop_req.clear()
                    self._stop_and_reset()
                finally:
                    self.link.end_transaction()
                return
        self._stop_req.clear()
        self.link.write(b"\x18")
        raise DeviceError(f"{self.link.name}: stop not confirmed: the thread reading the port did not hand it "
                          "over within 8 s (reset sent)")

    stop = abort

    def _abort_quietly(self) -> None:
        try:
            self.abort()
        except DeviceError:
            pass

    # ------------------------------------------------------------ dispensing
    def _ready(self) -> None:
        if self.needs_homing:
            raise DeviceError(f"{self.link.name}: controller in Alarm: homing is enabled ($22=1) and the plunger "
                              "has not been homed; home it first (GrblDispenser.home)")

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

    def _check_travel(self, dz_mm: float) -> None:
        """With soft limits on, the target must lie in GRBL's machine space [-$132, 0] (checked first)."""
        if not self.soft_limits:
            return
        z = self.status().z_mm
        travel = float(self.settings.get(132, 0.0))
        target = z + dz_mm
        if not -travel - 1e-6 <= target <= 1e-6:
            raise SafetyLimitError(f"{self.link.name}: moving the plunger {dz_mm:+.4f} mm from MPos Z={z:.3f} leaves "
                                   f"GRBL's machine space [-{travel:g}, 0] mm ($20=1, $132={travel:g}); nothing sent")

    def _move(self, mm: float, rate_ul_s: float) -> Status:
        """Push (mm > 0) or pull (mm < 0) the plunger and wait for the dwell's ok."""
        self._ready()
        if self._preamble_due:
            self._preamble()
        dz = mm * self.push_sign
        self._check_travel(dz)
        feed = rate_ul_s / self.syringe.ul_per_mm * 60.0
        self.command(f"G1 Z{dz:.4f} F{feed:.3f}")
        try:
            st = self.wait_idle()
        finally:
            pass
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
        return self._move(-mm, rate_ul_s)

    def barrier_clear(self, wait_s: float = 1.0) -> None:
        """Raise unless the light barrier on the probe pin (`Pn:P`) is clear within `wait_s`."""
        t_end = time.monotonic() + wait_s
        while True:
            st = self.status()
            if "P" not in st.pins:
                return
            if time.monotonic() > t_end:
                raise DeviceError(f"{self.link.name}: the light barrier (probe pin, Pn:P) is blocked before the drop "
                                  "started; clear or realign it (a hanging drop, a splash on the optics?)")
            time.sleep(0.02)

    def dispense_drop(self, step_ul: float = 0.1, rate_ul_s: float = 2.0, max_ul: float = 15.0,
                      detached=None) -> float:
        """Advance in small steps until a drop detaches; returns the volume pushed (uL).

        Detachment is read from `detached()` if given (a camera trigger or light barrier), else
        from the probe input of the status reports (a light barrier on the probe pin: `Pn:P`),
        which must be clear before the first step.
        """
        if detached is None:
            self.barrier_clear()
        pushed = 0.0
        while pushed < max_ul:
            mm = self._check(step_ul, rate_ul_s)
            st = self._move(mm, rate_ul_s)
            pushed += step_ul
            if (detached() if detached else "P" in st.pins):
                return pushed
        self._abort_quietly()
        raise DeviceError(f"{self.link.name}: no drop detached after {max_ul} uL; check the cannula and the "
                          "light barrier")

    def set(self, volume_ul: float, rate_ul_s: float | None = None):
        """Dispense `volume_ul` (at `rate_ul_s`, default the maximum flow); returns a done Status."""
        from .devices import Status

        return Status.run(lambda: self.dispense(volume_ul, rate_ul_s or self.syringe.max_flow_ul_s))

    def read(self) -> dict:
        """Named values with timestamps (time.time()): plunger MPos, state, volume pushed."""
        st = self.status()
        return {"z_mm": {"value": st.z_mm, "timestamp": st.t},
                "state": {"value": st.state, "timestamp": st.t},
                "dispensed_ul": {"value": self.position_mm * self.syringe.ul_per_mm, "timestamp": st.t}}

    def describe(self) -> dict:
        return {"backend": "grbl", "port": self.link.url, "firmware": self.firmware,
                "steps_per_mm": self.settings.get(102), "max_travel_mm": self.settings.get(132),
                "homing": self.homing, "soft_limits": self.soft_limits,
                "ul_per_mm": self.syringe.ul_per_mm, "max_flow_ul_s": self.syringe.max_flow_ul_s}
