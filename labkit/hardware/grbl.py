"""Syringe drop dispenser on a GRBL 1.1 stepper controller (the plunger on the Z axis).

The driver owns the conversions (uL <-> mm of plunger travel, pi d^2 / 4 uL per mm) and the
limits: it refuses a volume, rate or position outside the syringe's travel, the configured
maximum flow, or the firmware's `$110`/`$130` before anything moves.

Protocol facts (real GRBL 1.1h replies, tests/data/grbl-1.1h-transcripts.txt): every line is
answered `ok` or `error:N`; `?` is answered by a status report and no `ok`; `!` holds, `~`
resumes, 0x18 soft-resets (modal state is lost: the preamble G21 G91 is re-sent after every
reset), 0x85 cancels a jog; after ALARM:1/2 the firmware is silent until 0x18.

What the real firmware needs from a driver:
- status reports are in MPos or WPos after `$10`; WPos is turned into machine position with the
  last `WCO:` (read from `$#` at connect, updated whenever a report carries it);
- a move is done when the `ok` of a `G4 P0` dwell sent after it arrives (the planner is then
  empty); a `?` right after `ok` may still say Idle before the move starts;
- with `$22=1` the controller starts in Alarm: reported as such (`needs_homing`), never unlocked
  silently; `home()` runs `$H` with a timeout long enough for the cycle;
- the dispense direction is the rig file's `dispenser.syringe.push_direction` (+Z or -Z: the
  wiring, never a firmware setting); with homing on (`$22=1`) the home switch must sit at the
  plunger's retracted end and Z homes to + (to - with `$23` inverting Z), so a push direction
  toward the switch is refused at connect; with `$20=1` machine space is [-$132, 0] and every
  target is checked against it before anything moves;
- after ALARM:N the firmware discards a reset for 500 ms (longer on a loaded host) and then
  prints `[MSG:Reset to continue]` (ALARM:1/2): the driver waits for that line (or the window),
  resets, and re-sends the reset until the banner arrives, else raises;
- GRBL never moves slower than 1 mm/min (MINIMUM_FEED_RATE): a slower flow is refused, naming
  the minimum in uL/s; moves are rounded to whole steps ($102) as the firmware rounds them;
- a move's timeout follows from its own length and feed (plus acceleration and a margin); a
  feed hold (`!`, a hold button) that is not resumed within `hold_timeout_s` is stopped and named;
- status reports are parsed strictly: a garbled report raises GarbledReply and is polled again;
- the plunger position (`position_mm`) follows the controller's MPos from an origin (the MPos
  at connect or after homing), to the step: after any stop it is re-read from the controller,
  and `plunger_state()`/`restore_plunger()` carry it from one process to the next;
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
from .backends import register_backend
from .errors import GarbledReply, IncompleteReply, LinkLost, ReplyTimeout, StopNotConfirmed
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
_NUM = r"-?\d+(?:\.\d+)?"
_STATUS = re.compile(rf"<(Idle|Run|Hold|Jog|Alarm|Door|Check|Home|Sleep)(?::(\d))?\|(MPos|WPos):({_NUM}),({_NUM}),({_NUM})"
                     r"((?:\|[A-Za-z]+:[^|<>]*)*)>")
_FIELDS = {"Bf": re.compile(r"\d+,\d+"), "Ln": re.compile(r"\d+"), "F": re.compile(_NUM),
           "FS": re.compile(rf"{_NUM},{_NUM}"), "WCO": re.compile(rf"{_NUM},{_NUM},{_NUM}"),
           "Pn": re.compile(r"[XYZPDHRS]*"), "Ov": re.compile(r"\d+,\d+,\d+"), "A": re.compile(r"[SCFM]*")}
ALARM_WINDOW_S = 0.5  # report_alarm_message's delay: a reset sent sooner is discarded
#: how long after an ALARM line the driver waits for `[MSG:Reset to continue]` before resetting anyway, s
ALARM_MESSAGE_WAIT_S = 2.5
#: GRBL's MINIMUM_FEED_RATE (config.h): no move runs slower, mm/min
MIN_FEED_MM_MIN = 1.0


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
    push_sign: int = 1  # +1: +Z pushes the plunger in, -1: -Z does (the rig file's push_direction)

    @property
    def ul_per_mm(self) -> float:
        return math.pi * self.inner_diameter_mm ** 2 / 4

    @property
    def capacity_ul(self) -> float:
        return self.travel_mm * self.ul_per_mm

    @property
    def min_flow_ul_s(self) -> float:
        """The slowest flow GRBL runs: MINIMUM_FEED_RATE (1 mm/min) of plunger travel, uL/s."""
        return MIN_FEED_MM_MIN / 60.0 * self.ul_per_mm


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
    move_margin_s: float = 5.0  # added to a move's own duration (length / feed + acceleration) for its timeout
    hold_timeout_s: float = 30.0  # a feed hold not resumed within this is stopped and reported
    stall_s: float = 1.0
    banner_wait_s: float = 1.5  # per soft reset (+1.5 s after an ALARM:3: the banner follows the stop)
    reset_attempts: int = 3  # soft resets sent before the controller counts as silent
    firmware: str = ""
    settings: dict = field(default_factory=dict)
    position_mm: float = 0.0  # plunger travel used, mm (0 = full syringe)
    origin_z_mm: float | None = None  # controller MPos Z where position_mm is 0 (None: not yet read)
    state: str = ""  # controller state after connect/reset/home
    needs_homing: bool = False
    wco: tuple = (0.0, 0.0, 0.0)  # work coordinate offset, mm (MPos = WPos + WCO)
    _stop_req: threading.Event = field(default_factory=threading.Event, repr=False)
    _stop_done: threading.Event = field(default_factory=threading.Event, repr=False)
    _stop_error: DeviceError | None = field(default=None, repr=False)  # what the mover's reset raised
    _preamble_due: bool = field(default=False, repr=False)
    _pending_mm: float = field(default=0.0, repr=False)  # see restore_plunger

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
        if self.origin_z_mm is None:
            self.resync_position()  # position_mm (0: a full syringe) is counted from the MPos now
        else:
            self._reconcile_plunger()  # a restored plunger_state() against the controller's MPos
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
        if self.homing:
            # homing puts the plunger at its switch, which must be the retracted end (a full syringe):
            # Z homes toward + (MPos -$27 after it, machine space [-$132, 0]) unless $23 inverts Z
            # (then it homes to the - end), so every push must point away from the switch
            inverted = bool(int(st.get(23, 0)) & 4)
            away = 1 if inverted else -1
            if self.push_sign != away:
                travel = float(st.get(132, 0.0))
                side = "- end" if inverted else "+ end"
                space = f"machine space [-{travel:g}, 0] mm ($20=1), " if self.soft_limits else ""
                raise DeviceError(
                    f"{self.link.name}: the rig file's dispenser.syringe.push_direction "
                    f"{'+Z' if self.push_sign > 0 else '-Z'} points at the home switch: with homing on ($22=1) "
                    f"{space}Z homes to its {side} ($23={int(st.get(23, 0))}), which must be the plunger's "
                    f"retracted end (a full syringe), so a push must go {'+Z' if away > 0 else '-Z'}: set "
                    f"push_direction: {'+Z' if away > 0 else '-Z'} (nothing was moved)")

    @property
    def homing(self) -> bool:
        return bool(int(self.settings.get(22, 0)))

    @property
    def soft_limits(self) -> bool:
        return bool(int(self.settings.get(20, 0)))

    @property
    def push_sign(self) -> int:
        """+1 if +Z pushes the plunger in: the rig file's push_direction (the wiring), whatever $22 says."""
        return 1 if self.syringe.push_sign >= 0 else -1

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

    def reset(self, alarm_at: float | None = None, preamble: bool = True, alarm: str = "") -> None:
        """Soft reset (0x18) until the banner arrives; re-send the preamble unless homing is needed.

        `alarm_at` (time.monotonic() when an ALARM line arrived, `alarm` that line): the firmware
        discards a reset for 500 ms (stretched on a loaded host) and then prints `[MSG:Reset to
        continue]` for ALARM:1/2, so the first reset waits for that line (at most
        ALARM_MESSAGE_WAIT_S) and never goes inside the window; a reset that brings no banner
        within `banner_wait_s` is sent again (`reset_attempts` in all), at once when the message
        line shows up. An alarm lock left after the reset is unlocked with $X only when homing is
        off (position known); with `$22=1` it stays, and `needs_homing` says so.
        """
        with self.link.transaction():
            lines: list[str] = []
            if alarm_at is not None and alarm.strip() in ("ALARM:1", "ALARM:2"):
                self._await_reset_message(alarm_at, lines)  # only these two print the message
            elif alarm_at is not None:
                time.sleep(max(0.0, alarm_at + ALARM_WINDOW_S + 0.05 - time.monotonic()))
                self.link.drain()
            else:
                self.link.drain()
            got = False
            for attempt in range(max(1, self.reset_attempts)):
                self.link.write(b"\x18")
                got = self._await_banner(lines)
                if got:
                    break
            if not got:
                shown = [ln if len(ln) <= 30 else ln[:27] + "..." for ln in lines if ln][-2:]
                seen = repr(shown) if shown else "nothing"
                alarm = alarm or next((ln for ln in lines if ln.startswith("ALARM:")), "")
                if alarm_at is not None or alarm:
                    raise DeviceError(
                        f"{self.link.name}: the controller stayed silent after {alarm or 'an alarm'}: no GRBL banner "
                        f"after {self.reset_attempts} soft resets (got {seen}); the alarm has already stopped "
                        "motion: check the USB cable, then power-cycle the controller and home or unlock it "
                        "(labkit rig home / labkit rig unlock)")
                raise DeviceError(f"{self.link.name}: no GRBL banner after {self.reset_attempts} soft resets "
                                  f"({self.banner_wait_s:g} s each, got {seen}); the controller may still be "
                                  "moving: switch its power off")
            rest = self.link.read_available(0.03).decode(errors="replace")
            locked = "'$X' to unlock" in rest or any(ln.startswith("ALARM") or "'$X' to unlock" in ln for ln in lines)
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

    def _await_reset_message(self, alarm_at: float, lines: list) -> None:
        """After an ALARM line: wait for `[MSG:Reset to continue]` (or ALARM_MESSAGE_WAIT_S), never
        less than the firmware's 500 ms window."""
        earliest = alarm_at + ALARM_WINDOW_S + 0.05
        deadline = alarm_at + ALARM_MESSAGE_WAIT_S
        while time.monotonic() < deadline:
            try:
                line = self.link.read_until(b"\r\n", timeout_s=0.1).decode(errors="replace").strip()
            except IncompleteReply as exc:
                lines.append(exc.partial.decode(errors="replace"))
                continue
            except ReplyTimeout:
                continue
            lines.append(line)
            if line == "[MSG:Reset to continue]":
                break
        time.sleep(max(0.0, earliest - time.monotonic()))

    def _await_banner(self, lines: list) -> bool:
        """Read lines for `banner_wait_s`: True once the banner came; False without it (a reset
        discarded: the `[MSG:Reset to continue]` line then ends the wait early)."""
        deadline = time.monotonic() + self.banner_wait_s
        extended = False
        while time.monotonic() < deadline:
            try:
                line = self.link.read_until(b"\r\n", timeout_s=0.1).decode(errors="replace")
            except IncompleteReply as exc:
                partial = exc.partial.decode(errors="replace")
                lines.append(partial)
                if "Grbl " in partial:  # the banner arrived, only its line end is missing
                    return True
                continue
            except ReplyTimeout:
                continue
            lines.append(line.strip())
            if line.startswith("Grbl "):
                return True
            if line.startswith("ALARM:") and not extended:  # a reset in motion: the banner follows the stop
                deadline += 1.5
                extended = True
            if line.strip() == "[MSG:Reset to continue]":
                return False  # the alarm window just ended: reset again now
        return False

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
        st = self.status()
        self.origin_z_mm = st.z_mm  # the home switch is the retracted end: a full syringe
        return st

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
                except IncompleteReply:
                    raise
                except ReplyTimeout:
                    if time.monotonic() < deadline - 1e-3:
                        self._check_stop()
                        continue
                    raise ReplyTimeout(f"{self.link.name}: no reply within {total:g} s (to {line!r})") from None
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
                    try:
                        self._status_line(reply)  # a late status report (keeps the WCO current)
                    except GarbledReply:
                        pass  # not this command's reply; the next report is read afresh
                    continue
                if reply:
                    got.append(reply)

    def _raise_alarm(self, reply: str, where: str) -> None:
        """An ALARM line arrived: wait for the firmware's window, reset until the banner, raise."""
        at = time.monotonic()
        code = _code(reply[6:])
        what = f"{self.link.name}: {reply} {where} ({ALARMS.get(code, 'unknown alarm')})"
        try:
            self.reset(alarm_at=at, alarm=reply)
        except DeviceError as exc:
            raise GrblError(f"{what}; the controller did not come back after a soft reset ({exc})") from None
        extra = "; homing needed before the next move" if self.needs_homing else ""
        raise GrblError(f"{what}; motion stopped and controller reset{extra}")

    def _status_line(self, line: str) -> Status | None:
        """Parse a status report strictly; None for a line that is no report, GarbledReply for a
        report that does not parse (line noise: '<Run|MPos:0.000,0.000,0..68|...')."""
        if not line.startswith("<"):
            return None
        m = _STATUS.fullmatch(line)
        fields = {}
        if m:
            for f in m.group(7).strip("|").split("|") if m.group(7) else ():
                key, _, val = f.partition(":")
                pattern = _FIELDS.get(key)
                if pattern is None or not pattern.fullmatch(val) or key in fields:
                    m = None
                    break
                fields[key] = val
        if not m:
            raise GarbledReply(f"{self.link.name}: garbled status report {line!r}", reply=line)
        if "WCO" in fields:
            self.wco = tuple(float(v) for v in fields["WCO"].split(","))
        z = float(m.group(6))
        if m.group(3) == "WPos":
            z += self.wco[2]
        fs = float(fields.get("FS", fields.get("F", "0")).split(",")[0])
        state = m.group(1) + (f":{m.group(2)}" if m.group(2) else "")
        return Status(state, z, fs, fields.get("Pn", ""), time.time())

    def status(self, timeout_s: float | None = None, attempts: int = 3) -> Status:
        """Poll `?` and parse the report (no `ok` follows it); a garbled report is polled again
        (`attempts` in all) before GarbledReply is raised."""
        with self.link.transaction():
            for attempt in range(attempts):
                self.link.write(b"?")
                deadline = time.monotonic() + (self.link.timeout_s if timeout_s is None else timeout_s)
                while True:
                    line = self.link.read_until(b"\r\n", timeout_s).decode(errors="replace").strip()
                    try:
                        st = self._status_line(line)
                    except GarbledReply:
                        if attempt == attempts - 1:
                            raise
                        break  # poll again
                    if st:
                        return st
                    if line.startswith("ALARM:"):
                        self._raise_alarm(line, "during a status poll")
                    if time.monotonic() > deadline:
                        raise ReplyTimeout(f"{self.link.name}: no status report (last reply {line!r})")
            raise AssertionError("unreachable")  # pragma: no cover

    def move_duration_s(self, mm: float, feed_mm_min: float) -> float:
        """How long GRBL takes for a move of `mm` at `feed_mm_min` (at least MIN_FEED_MM_MIN, at
        most the $112 max rate): length / feed plus the time to accelerate and decelerate at $122
        (mm/s^2), s."""
        feed = max(feed_mm_min, MIN_FEED_MM_MIN)
        if self.settings.get(112):
            feed = min(feed, float(self.settings[112]))
        v = feed / 60.0
        accel = float(self.settings.get(122, 10.0)) or 10.0
        return abs(mm) / v + v / accel

    def wait_idle(self, on_status=None, expected_s: float = 0.0) -> Status:
        """Wait until every move sent so far is done: send `G4 P0` and poll `?` until its `ok`.

        The dwell's ok is GRBL's own "all earlier motion finished"; a `?` Idle alone is not
        trusted (right after `ok` it can precede the move's start). The timeout is the moves' own
        duration (`expected_s`, s: `move_duration_s` of what was sent) plus `move_margin_s`, not
        counting time in a feed hold; a hold longer than `hold_timeout_s` is stopped and reported.
        A move that makes no progress for `stall_s` is stopped as a stall; a `stop()` from another
        thread ends it too. A garbled report is skipped and polled again (5 in a row raise).
        """
        limit = expected_s + self.move_margin_s
        with self.link.transaction():
            self.link.write(b"G4 P0\n")
            t0 = time.monotonic()
            last_z, last_change = None, time.monotonic()
            pins, done, st = "", False, None
            hold_since, held_s, garbled = None, 0.0, 0
            while True:
                self._check_stop()
                self.link.write(b"?")
                st = None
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
                    try:
                        st = self._status_line(line)
                    except GarbledReply:
                        garbled += 1
                        if garbled >= 5:
                            self._stop_and_reset()
                            raise
                        break  # poll again
                    if st:
                        garbled = 0
                        break
                if st is None:
                    time.sleep(self.poll_s)
                    continue
                pins += st.pins
                if on_status:
                    on_status(st)
                if done:
                    st.pins = pins
                    return st
                if st.state == "Alarm":
                    self._raise_alarm("ALARM:?", "(controller in Alarm during a move)")
                now = time.monotonic()
                if st.state.startswith("Hold"):
                    hold_since = now if hold_since is None else hold_since
                    if now - hold_since > self.hold_timeout_s:
                        self._stop_and_reset()
                        raise DeviceError(f"{self.link.name}: feed hold ({st.state}) at Z={st.z_mm:.3f} mm not resumed "
                                          f"within {self.hold_timeout_s:g} s (a hold button, or '!' from another "
                                          "program?); motion stopped")
                elif hold_since is not None:
                    held_s += now - hold_since
                    hold_since = None
                if last_z is None or abs(st.z_mm - last_z) > 1e-4 or st.state.startswith("Hold"):
                    last_z, last_change = st.z_mm, now
                elif now - last_change > self.stall_s:
                    self._stop_and_reset()
                    raise DeviceError(f"{self.link.name}: plunger stalled at Z={st.z_mm:.3f} mm "
                                      f"(no progress for {self.stall_s} s); motion stopped")
                in_hold = now - hold_since if hold_since is not None else 0.0
                if now - t0 - held_s - in_hold > limit:
                    self._stop_and_reset()
                    raise DeviceError(f"{self.link.name}: move did not finish within {limit:.1f} s (its own "
                                      f"{expected_s:.1f} s at the commanded feed + {self.move_margin_s:g} s); "
                                      "stopped")
                time.sleep(self.poll_s)

    def _check_stop(self) -> None:
        """In the thread that owns the replies: carry out a stop() asked for by another thread."""
        if not self._stop_req.is_set():
            return
        try:
            self._stop_and_reset()
            self._stop_error = None
        except DeviceError as exc:
            self._stop_error = exc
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
                except LinkLost:
                    raise
                except DeviceError:
                    continue
                try:
                    st = self._status_line(line)
                except GarbledReply:
                    continue
                if st and st.state in ("Hold:0", "Idle", "Alarm", "Door:0", "Check"):
                    break
                time.sleep(0.01)
            self.reset(preamble=False)  # the banner confirms the stop; G21 G91 goes before the next move
            self.resync_position(quiet=True)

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
                err = self._stop_error
                if err is not None:  # the mover's reset failed: its kind (a lost link?) is kept
                    raise (LinkLost if isinstance(err, LinkLost) else StopNotConfirmed)(str(err)) from err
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
        raise StopNotConfirmed(f"{self.link.name}: stop not confirmed: the thread reading the port did not hand "
                               "it over within 8 s (reset sent)")

    def stop(self) -> None:
        """`abort()`, typed: returns once the controller confirmed the stop (its reset banner);
        raises LinkLost when the port failed (reopen with `reconnect()` and stop again), else
        StopNotConfirmed (the message says what the controller did)."""
        try:
            self.abort()
        except (LinkLost, StopNotConfirmed):
            raise
        except DeviceError as exc:
            raise StopNotConfirmed(str(exc)) from exc

    def reconnect(self, attempts: int = 2, wait_s: float = 0.1) -> None:
        """Close and reopen the port (LinkLost if it stays away); the controller's state is left
        as it is: `stop()` or `connect()` next."""
        self.link.reconnect(attempts=attempts, wait_s=wait_s)

    def _abort_quietly(self) -> None:
        try:
            self.abort()
        except DeviceError:
            pass

    # ------------------------------------------------------------ dispensing
    def _ready(self) -> None:
        if self.needs_homing:
            raise DeviceError(f"{self.link.name}: controller in Alarm: homing is enabled ($22=1) and the plunger "
                              "has not been homed; home it first: labkit rig home RIG_FILE (or unlock without "
                              "homing: labkit rig unlock RIG_FILE)")

    def check_rate(self, rate_ul_s: float) -> None:
        """SafetyLimitError unless GRBL runs `rate_ul_s` as given: above syringe.max_flow_ul_s, or
        below its minimum feed (MIN_FEED_MM_MIN of plunger travel, which it would silently run
        faster). Touches no device: a protocol is checked with it before anything moves."""
        self._check_rate(rate_ul_s)

    def _check_rate(self, rate_ul_s: float) -> None:
        s = self.syringe
        if not (math.isfinite(rate_ul_s) and 0 < rate_ul_s <= s.max_flow_ul_s):
            raise SafetyLimitError(f"flow {rate_ul_s} uL/s is outside (0, {s.max_flow_ul_s:.3f}] uL/s "
                                   "(syringe.max_flow_ul_s and the firmware's $112 max rate)")
        if rate_ul_s < s.min_flow_ul_s - 1e-12:
            raise SafetyLimitError(f"flow {rate_ul_s} uL/s is below GRBL's minimum feed of {MIN_FEED_MM_MIN:g} mm/min "
                                   f"= {s.min_flow_ul_s:.4f} uL/s for this syringe ({s.inner_diameter_mm:g} mm bore): "
                                   "the firmware would run it faster; use a narrower syringe or a higher rate")

    def _steps(self, mm: float, volume_ul: float) -> float:
        """`mm` rounded to whole motor steps ($102, half a step up), as the firmware moves, mm;
        a volume of less than half a step is refused."""
        spm = self.syringe.steps_per_mm
        n = math.floor(mm * spm + 0.5)
        if n == 0:
            raise SafetyLimitError(f"{volume_ul} uL is {mm * 1e3:.2f} um of plunger travel, which rounds to no motor "
                                   f"step (one step: {1e3 / spm:.2f} um = {self.syringe.ul_per_mm / spm:.4f} uL)")
        return n / spm

    def _check(self, volume_ul: float, rate_ul_s: float) -> float:
        s = self.syringe
        if not math.isfinite(volume_ul) or volume_ul <= 0:
            raise SafetyLimitError(f"dispense volume must be a positive number of uL, got {volume_ul}")
        self._check_rate(rate_ul_s)
        mm = self._steps(volume_ul / s.ul_per_mm, volume_ul)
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

    # ------------------------------------------------------------ plunger position
    def _travel_from_mpos(self, z_mm: float) -> float:
        """Plunger travel used (mm) at machine Z `z_mm`, in whole motor steps as the firmware counts."""
        spm = self.syringe.steps_per_mm
        return round((z_mm - self.origin_z_mm) * self.push_sign * spm) / spm

    def resync_position(self, quiet: bool = False) -> bool:
        """Re-read the plunger position from the controller's MPos (after a stop, an alarm, a
        resume): position_mm = (MPos - origin_z_mm) x push direction, mm. Without an origin yet
        the current MPos becomes it (position_mm kept). True if the controller answered.

        With `quiet`, a controller that does not answer leaves position_mm as it is (False)."""
        try:
            z = self.status().z_mm
        except DeviceError:
            if quiet:
                return False
            raise
        if self.origin_z_mm is None:
            self.origin_z_mm = z - self.position_mm * self.push_sign
        self.position_mm = self._travel_from_mpos(z)
        return True

    def plunger_state(self) -> dict:
        """What a session stores to carry the plunger position to the next process: travel used
        (mm), the MPos origin (mm), the syringe's uL per mm and the volume used (uL); and
        `pending_mm` while a restored state has not been reconciled with the controller yet."""
        out = {"position_mm": self.position_mm, "origin_z_mm": self.origin_z_mm,
               "ul_per_mm": self.syringe.ul_per_mm, "used_ul": self.position_mm * self.syringe.ul_per_mm}
        if self._pending_mm:
            out["pending_mm"] = self._pending_mm
        return out

    def restore_plunger(self, state: dict) -> None:
        """Take a stored `plunger_state()` (before `connect()`, or on a connected dispenser).

        If the controller kept its MPos (same power cycle), the position is re-read from it;
        if MPos shows less travel than stored (a power cycle puts MPos back at 0), the stored
        travel is kept and the origin moved to match, so the travel check never allows more than
        is left. `state["pending_mm"]` (mm, optional): travel a move in progress when the state was
        stored may have used on top (a process killed mid-drop); with MPos lost it counts as used."""
        self.position_mm = float(state.get("position_mm", 0.0))
        origin = state.get("origin_z_mm")
        self.origin_z_mm = None if origin is None else float(origin)
        self._pending_mm = max(0.0, float(state.get("pending_mm") or 0.0))
        if self.settings and self.link.is_open:  # connected: reconcile now (connect() does it otherwise)
            self._reconcile_plunger()

    def _reconcile_plunger(self) -> None:
        if self.origin_z_mm is None:
            return
        z = self.status().z_mm
        stored = self.position_mm
        from_mpos = self._travel_from_mpos(z)
        if from_mpos >= stored - 0.5 / self.syringe.steps_per_mm:  # MPos kept (or moved on): its word
            self.position_mm = from_mpos
        else:  # MPos lost: keep the stored travel used, and what a move cut off may have pushed
            self.position_mm = min(stored + self._pending_mm, self.syringe.travel_mm)
            self.origin_z_mm = z - self.position_mm * self.push_sign
        self._pending_mm = 0.0

    def unlock(self) -> Status:
        """`$X`: leave the alarm lock without homing (the plunger position is then taken on trust)."""
        self.command("$X")
        self.needs_homing = False
        self.state = "Idle"
        self._preamble()
        return self.status()

    def _move(self, mm: float, rate_ul_s: float) -> Status:
        """Push (mm > 0) or pull (mm < 0) the plunger and wait for the dwell's ok.

        position_mm then follows the controller's MPos (to the step). After any failure it is
        re-read from the controller; if nothing answers, a push counts as done in full (the
        travel check then never allows more than is left)."""
        self._ready()
        if self._preamble_due:
            self._preamble()
        dz = mm * self.push_sign
        self._check_travel(dz)
        feed = rate_ul_s / self.syringe.ul_per_mm * 60.0
        if self.origin_z_mm is None:
            self.resync_position()  # the first move: MPos now is position_mm (0: a full syringe)
        before = self.position_mm
        try:
            self.command(f"G1 Z{dz:.4f} F{feed:.3f}")
            st = self.wait_idle(expected_s=self.move_duration_s(mm, feed))
        except BaseException:
            if not self.resync_position(quiet=True) and mm > 0:
                self.position_mm = max(self.position_mm, before + mm)  # nobody answers: assume the worst
            raise
        self.position_mm = self._travel_from_mpos(st.z_mm)
        return st

    def dispense(self, volume_ul: float, rate_ul_s: float) -> Status:
        """Push `volume_ul` (uL, rounded to whole motor steps) at `rate_ul_s` (uL/s, at least
        `syringe.min_flow_ul_s`) and wait until the plunger stops."""
        mm = self._check(volume_ul, rate_ul_s)
        return self._move(mm, rate_ul_s)

    def prime(self, volume_ul: float = 5.0, rate_ul_s: float = 5.0) -> Status:
        """Push liquid through the cannula to fill it (the drops formed are discarded)."""
        return self.dispense(volume_ul, rate_ul_s)

    def retract(self, volume_ul: float, rate_ul_s: float = 5.0) -> Status:
        """Pull the plunger back by `volume_ul` (draws the pendant liquid back in)."""
        s = self.syringe
        if not math.isfinite(volume_ul) or volume_ul <= 0:
            raise SafetyLimitError(f"retract volume must be a positive number of uL, got {volume_ul}")
        mm = volume_ul / s.ul_per_mm
        if mm > self.position_mm + 0.5 / s.steps_per_mm:
            raise SafetyLimitError(f"retracting {volume_ul} uL would move the plunger past its start "
                                   f"({self.position_mm * s.ul_per_mm:.2f} uL dispensed so far)")
        self._check_rate(rate_ul_s)
        return self._move(-min(self._steps(mm, volume_ul), self.position_mm), rate_ul_s)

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
            pushed += mm * self.syringe.ul_per_mm  # whole steps: what the plunger really pushed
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

    def data_keys(self) -> dict:
        """What `read()` returns, key by key (no device I/O)."""
        from .devices import data_key

        return {"z_mm": data_key("number", "mm"), "state": data_key("string"),
                "dispensed_ul": data_key("number", "uL")}

    def describe(self) -> dict:
        """What the driver knows without asking the controller: the backend, port, syringe and
        push direction, and the firmware and settings read at the last connect (empty before)."""
        return {"backend": "grbl", "port": self.link.url, "firmware": self.firmware,
                "steps_per_mm": self.settings.get(102), "max_travel_mm": self.settings.get(132),
                "max_rate_mm_min": self.settings.get(112),
                "homing": self.homing, "soft_limits": self.soft_limits,
                "push_direction": "+Z" if self.push_sign > 0 else "-Z",
                "ul_per_mm": round(self.syringe.ul_per_mm, 4), "max_flow_ul_s": round(self.syringe.max_flow_ul_s, 4)}

    def probe(self) -> dict:
        """What the connected controller reports now (for `rig check`): its state (saying when it
        needs homing), whether it does, and the plunger's MPos Z (mm)."""
        st = self.status()
        return {"state": st.state + (" (needs homing: $22=1)" if self.needs_homing else ""),
                "needs_homing": self.needs_homing, "z_mm": st.z_mm}


def from_rig_file(spec, url: str | None, log_path=None) -> GrblDispenser:
    """The GRBL dispenser of a rig file's `dispenser:` section (config.DispenserSpec) on port `url`."""
    sy = spec.syringe
    return GrblDispenser(SerialLink(url, "dispenser", spec.baudrate, spec.timeout_s, log_path=log_path),
                         SyringeConfig(sy.inner_diameter_mm, sy.travel_mm, sy.max_flow_ul_s, sy.steps_per_mm,
                                       push_sign=sy.push_sign))


register_backend("dispenser", "grbl", from_rig_file, "GRBL 1.1 stepper controller pushing the plunger")
