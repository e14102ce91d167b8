"""GRBL 1.1h simulator driving a syringe plunger, byte for byte as the real firmware answers.

Follows the replies recorded from real firmware (tests/data/grbl-1.1h-transcripts.txt, and every
exchange of tests/data/grbl-1.1h-firmware, which tests/test_grbl_sim_replay.py replays against it):
`ok` or `error:N` per line (an empty line too), with gc_execute_line's and system_execute_line's
codes and their order of checks (`X` -> 2, `G1 X1 G0 Z1` -> 24, `G2 Z1 F10` -> 32, `M3 M4` -> 21,
`G59.1` -> 23, `T300` -> 38, `$0=2` -> 6, `$J=G1 ...` -> 16, `$J=` outside Idle/Jog -> 8, ...);
`?` answers a status report with no `ok`; 0x18 soft reset (modal state back to G0 G21 G90 F0);
`$J=` jogs past soft limits give error:15 while G-code moves alarm (ALARM:2) and leave the
firmware silent until a soft reset. Motion follows the commanded feed with the `$120`
acceleration, capped by `$110` and never slower than MINIMUM_FEED_RATE (1 mm/min); targets are
rounded to whole steps (`$100`-`$102`) from the parser's unrounded position, as the planner does.

Timing and state as the 1.1h firmware has them (DESIGN.md section 4):
- status reports follow `$10` (bit 0: MPos, else WPos; bit 1: `Bf:` planner blocks and serial
  bytes free), carry `WCO:` every 10 (idle) or 30 (busy) reports and `Ov:` on the report after it
  and then every 10/20 (the first report after a reset or a G92/G92.1 carries WCO); `Pn:` lists
  the active inputs: `pins` held active (grbl-sim reads all: "PXYZRHS") and the probe input (the
  light barrier: blocked for `barrier_s` after a drop detaches, as a pulse-stretching module holds it);
- `!` decelerates at the acceleration (Hold:1) to Hold:0; a hold that comes in the move's last
  PREP_S (already in the segment buffer) lets it run out; `~` resumes only a completed hold; in
  Hold:0 lines wait in the serial buffer until `~`; `!` when idle holds at once (Hold:0); `!` or
  0x85 in a jog cancel it (decelerate, Idle, jog blocks dropped); `$J=` without axis words jogs to
  machine zero, as the 1.1h parser does;
- after ALARM:N it waits `alarm_window_s` (500 ms; longer on a loaded host; a reset meanwhile
  is discarded), then `[MSG:Reset to continue]` for ALARM:1/2 (critical: nothing else is heard,
  not even `?`, until a reset, which answers the open line's ok first); a reset in motion (Run,
  Jog, Hold:1, homing) answers ALARM:3 (ALARM:6), then after the window a dwell's pending ok and
  the banner, and locks; input during that window is lost; a reset in a completed hold gives Idle;
- a dwell `G4 Pn` is answered once all earlier motion is done and n s have passed (later lines
  wait in the serial buffer); G-code during a jog or an alarm is error:9;
- `$22=1` at power-up starts in Alarm; `$H` homes (error:5 with homing off; MPos = -$27 after
  it; with the Z limit input held active the pull-off fails: ALARM:8, ok, banner, locked);
  `$20=1` without homing is error:10, `$22=0` also clears `$20`; `$#`, `$N`, `$I` only in Idle or
  Alarm; `$C` toggles check mode (leaving it resets); integer settings print without decimals;
- `build` is the `$I` date (20190830, gnea/grbl master; 20190825, the v1.1h tag);
- bytes act in the order sent, as over a UART; `batched_input` makes each write arrive whole,
  as over grbl-sim's pseudo-terminal: its real-time bytes are served first, in firmware order
  (status, hold/cancel, resume), then its lines are parsed;
- `start_delay_s` (default 0) delays the planner's start of a move queued while idle: `?`
  then answers Idle although `ok` came, the race the real firmware shows 0-2 times in 30 moves;
- `garble_reports` (default 0): that many of the next status reports arrive garbled (a doubled
  decimal point, `0..068`, as line noise on the real link gave).
Known departures: G28/G30/G10 answer ok without moving or storing; arcs and probes (G2/G3, G38.x)
move straight to their end point; no inches (G20 is accepted and ignored);
the G92 offset survives a soft reset (it stands for a stored G54 offset too); `?` is answered
during homing (the firmware defers it).

The Z axis pushes the plunger of a syringe: volume = travel x pi d^2 / 4. Liquid collects as a
pendant drop at the cannula and detaches when it reaches Tate's law volume
(V = f 2 pi r sigma / (rho g), Harkins-Brown factor f); a detachment is latched on the probe input
(`Pn:P` in the next status report), as a light barrier wired to the probe pin would show it.
"""

from __future__ import annotations

import math
import re
import time
from dataclasses import dataclass, field

from .base import DeviceSim

BANNER = "Grbl 1.1h ['$' for help]"
DEFAULT_SETTINGS = {
    0: "10", 1: "25", 2: "0", 3: "0", 4: "0", 5: "0", 6: "0", 10: "1", 11: "0.010", 12: "0.002", 13: "0",
    20: "0", 21: "0", 22: "0", 23: "0", 24: "25.000", 25: "500.000", 26: "250", 27: "1.000", 30: "1000",
    31: "0", 32: "0", 100: "250.000", 101: "250.000", 102: "250.000", 110: "500.000", 111: "500.000",
    112: "500.000", 120: "10.000", 121: "10.000", 122: "10.000", 130: "200.000", 131: "200.000", 132: "200.000",
}
MINIMUM_FEED_RATE = 1.0  # mm/min (config.h): no move is planned slower
PREP_S = 0.05  # s of motion already in the stepper's segment buffer (6 segments of 10 ms): a hold cannot slow it
_BOOLEAN_SETTINGS = {4, 5, 6, 13, 20, 21, 22, 32}  # stored as a flag: any non-zero value reads 1
_INTEGER_SETTINGS = {0, 1, 2, 3, 10, 23, 26}  # uint8 settings: the value truncated
_ROUNDED_SETTINGS = {30, 31}  # spindle rpm: printed without decimals
_AXES = "XYZ"
_MOTION_NAMES = {0: "G0", 1: "G1", 2: "G2", 3: "G3", 38.2: "G38.2", 38.3: "G38.3", 38.4: "G38.4", 38.5: "G38.5",
                 80: "G80"}
# status codes (report.h)
E_LETTER, E_NUMBER, E_STATEMENT, E_NEGATIVE, E_DISABLED, E_PULSE, E_IDLE, E_LOCK, E_SOFT = 1, 2, 3, 4, 5, 6, 8, 9, 10
E_TRAVEL, E_JOG, E_UNSUPPORTED, E_MODAL, E_FEED, E_NOT_INT, E_CONFLICT, E_REPEATED = 15, 16, 20, 21, 22, 23, 24, 25
E_NO_AXIS, E_VALUE_MISSING, E_G53, E_AXIS_EXIST = 26, 28, 30, 31
E_NO_PLANE, E_NO_OFFSETS, E_UNUSED, E_MAX = 32, 35, 36, 38


def _round(x: float) -> int:
    """printFloat with no decimals: half away from zero."""
    return int(math.floor(abs(x) + 0.5)) * (1 if x >= 0 else -1)


def _read_float(text: str, i: int):
    """GRBL's read_float: sign, digits, one decimal point; (value, next index) or None."""
    m = re.match(r"[-+]?(\d+\.?\d*|\.\d+)", text[i:])
    if not m:
        return None
    return float(m.group(0)), i + m.end()


@dataclass
class Move:
    start: tuple
    end: tuple
    feed: float  # mm/min
    jog: bool = False
    dwell_s: float = 0.0
    t0: float | None = None  # start time, set when it becomes active
    v0: float = 0.0  # mm/s: speed at the start (a feed hold's deceleration)
    decel: bool = False  # a feed hold's deceleration: starts at v0, slows at the acceleration

    def duration(self, accel: float) -> float:
        if self.dwell_s:
            return self.dwell_s
        d = math.dist(self.start, self.end)
        if self.decel:
            return (self.v0 - math.sqrt(max(self.v0 ** 2 - 2 * accel * d, 0.0))) / accel if d else 0.0
        v = self.feed / 60.0
        if d == 0 or v == 0:
            return 0.0
        t_acc = v / accel
        if accel * t_acc ** 2 >= d:  # triangle profile
            return 2 * math.sqrt(d / accel)
        return d / v + t_acc

    def _distance(self, tau: float, accel: float) -> float:
        d = math.dist(self.start, self.end)
        T = self.duration(accel)
        tau = min(max(tau, 0.0), T)
        if self.decel:
            return min(self.v0 * tau - 0.5 * accel * tau ** 2, d)
        v = self.feed / 60.0
        t_acc = v / accel
        if accel * t_acc ** 2 >= d:
            half = T / 2
            return 0.5 * accel * tau ** 2 if tau <= half else d - 0.5 * accel * (T - tau) ** 2
        if tau < t_acc:
            return 0.5 * accel * tau ** 2
        if tau < T - t_acc:
            return 0.5 * accel * t_acc ** 2 + v * (tau - t_acc)
        return d - 0.5 * accel * (T - tau) ** 2

    def speed(self, tau: float, accel: float) -> float:
        """mm/s at `tau` s into the move."""
        T = self.duration(accel)
        if self.dwell_s or tau >= T or T == 0:
            return 0.0
        if self.decel:
            return max(self.v0 - accel * tau, 0.0)
        return min(accel * tau, accel * (T - tau), self.feed / 60.0)

    def position(self, tau: float, accel: float) -> tuple:
        d = math.dist(self.start, self.end)
        if self.dwell_s or d == 0:
            return self.end if tau >= self.duration(accel) else self.start
        f = self._distance(tau, accel) / d
        return tuple(a + (b - a) * f for a, b in zip(self.start, self.end))


@dataclass
class Syringe:
    """Syringe and cannula of the simulated dispenser (mm, uL, SI liquid properties)."""

    inner_diameter_mm: float = 4.61  # a 1 mL glass syringe
    cannula_outer_radius_mm: float = 0.155
    harkins_brown: float = 0.65
    rho: float = 998.0
    sigma: float = 0.0728
    push_sign: int = 1  # +1: +Z pushes the plunger in; -1: -Z does (home switch at the retracted end)
    pendant_ul: float = 0.0
    drops: int = 0
    drop_volumes_ul: list = field(default_factory=list)

    @property
    def ul_per_mm(self) -> float:
        return math.pi * self.inner_diameter_mm ** 2 / 4

    @property
    def detach_ul(self) -> float:
        r = self.cannula_outer_radius_mm * 1e-3
        return self.harkins_brown * 2 * math.pi * r * self.sigma / (self.rho * 9.81) * 1e9


class GrblSim(DeviceSim):
    """See the module docstring. `on_drop(volume_ul)` is called when a drop detaches.

    `build`: the `$I` build date (20190830: gnea/grbl master; 20190825: the v1.1h tag).
    `pins`: input pins held active, reported in `Pn:` (grbl-sim, the firmware's host build,
    reads every input active: "PXYZRHS"); an active Z limit fails homing's pull-off (ALARM:8).
    `batched_input`: a write's bytes arrive together (grbl-sim's pseudo-terminal), see `handle`.
    """

    def __init__(self, faults=None, syringe: Syringe | None = None, on_drop=None, settings: dict | None = None,
                 start_delay_s: float = 0.0, barrier_s: float = 0.25, alarm_window_s: float = 0.5,
                 garble_reports: int = 0, build: str = "20190830", pins: str = "", batched_input: bool = False,
                 **kw):
        super().__init__(faults, **kw)
        self.settings = dict(DEFAULT_SETTINGS)
        for k, v in (settings or {}).items():  # as stored in EEPROM before power-up
            self.settings[int(k)] = str(v)
        self.syringe = syringe or Syringe()
        self.on_drop = on_drop
        self.start_delay_s = start_delay_s
        self.barrier_s = barrier_s
        self.alarm_window_s = alarm_window_s  # report_alarm_message's delay: resets meanwhile are discarded
        self.garble_reports = garble_reports
        self.build = build
        unknown = set(pins) - set("PXYZDRHS")
        if unknown:
            raise ValueError(f"unknown input pin(s) {''.join(sorted(unknown))!r}; known: PXYZDRHS")
        self.pins = pins
        self.batched_input = batched_input
        self.pos = (0.0, 0.0, 0.0)
        self.gc_pos = None  # the parser's position (unrounded targets); None: the machine position
        self.g92 = (0.0, 0.0, 0.0)  # work coordinate offset (G92), reported as WCO
        self.queue: list[Move] = []
        self.state = "Idle"
        self.hold: str | None = None  # "stopping" (Hold:1, or a jog being cancelled), "done" (Hold:0)
        self.jog_cancel = False  # the hold in progress cancels a jog (ends Idle, jog blocks dropped)
        self.alarm_silent = False  # after ALARM:1/2 nothing is answered until 0x18
        self.alarm_t = -1e9  # when the last ALARM:N was printed (resets within 500 ms are discarded)
        self.busy_until = -1e9  # a reset's re-initialisation after an alarm: input meanwhile is lost
        self.locked = False  # alarm lock (needs $X or $H)
        self.check_mode = False
        self.barrier_until = -1.0  # probe pin blocked until then (monotonic s)
        self.rx = bytearray()  # the serial receive buffer: lines not parsed yet
        self.sync: dict | None = None  # the dwell or homing cycle the line parser waits for
        self.wco_count = 0
        self.ovr_count = 0
        self._reset_modal()
        self.booted = time.monotonic()
        self.reply("\r\n" + BANNER)
        if self.settings[22] == "1":  # HOMING_INIT_LOCK: power-up in Alarm until $H or $X
            self.locked = True
            self.state = "Alarm"
            self.reply("[MSG:'$H'|'$X' to unlock]")

    def _reset_modal(self):
        """gc_init: G0 G54 G17 G21 G90 G94 M5 M9 T0 F0 S0 (the work offset `g92` is kept: it stands
        for the stored G54 offset too)."""
        self.motion = 0
        self.absolute = True
        self.feed_rate = 0.0
        self.spindle = "M5"
        self.coolant = "M9"
        self.tool = 0
        self.speed = 0.0

    # ------------------------------------------------------------ physics
    @property
    def accel(self) -> float:
        return float(self.settings[122])

    def advance(self) -> None:
        now = time.monotonic()
        self._advance_motion(now)
        self._advance_sync(now)
        self._pump()

    def _sync_ready(self) -> bool:
        """protocol_buffer_synchronize: the planner is empty and no cycle runs (a hold whose last
        block is all in the segment buffer has released the planner)."""
        if self.hold == "done":
            return False  # the suspend loop: nothing is parsed until `~`
        if not self.queue:
            return True
        if self.hold == "stopping" and len(self.queue) == 1 and not self.queue[0].decel:
            m = self.queue[0]
            return m.t0 is not None and m.duration(self.accel) - (time.monotonic() - m.t0) <= PREP_S
        return False

    def _advance_sync(self, now: float) -> None:
        """Answer a dwell or homing cycle once due."""
        while self.sync is not None and self._sync_ready():
            if self.sync.get("t_start") is None:
                self.sync["t_start"] = now
            if now - self.sync["t_start"] < self.sync["dwell_s"]:
                return
            done, self.sync = self.sync, None
            if done["kind"] == "home":
                self._home_done()
            else:
                self.reply("ok")

    def _home_done(self) -> None:
        pulloff = float(self.settings[27])
        if "Z" in self.pins:  # the switch still reads active after the pull-off: ALARM:8
            sign = 1.0 if int(self.settings[23]) & 4 else -1.0  # the pull-off leaves the switch
            self.pos = (self.pos[0], self.pos[1], sign * pulloff)
            self.gc_pos = None
            self.reply("ALARM:8")
            self.alarm_t = time.monotonic()
            self.locked = True
            self.state = "Alarm"
            return self._restart(delay=self.alarm_window_s, ok=True)
        self.pos = tuple(-pulloff for _ in range(3))
        self.gc_pos = None
        self.locked = False
        self.state = "Idle"
        self.reply("ok")

    def _advance_motion(self, now: float) -> None:
        while self.queue:
            m = self.queue[0]
            if self.hold == "done" or "stall" in self.faults:
                return  # held, or a stalled motor: no progress
            if m.t0 is None:
                m.t0 = now
            if now < m.t0:
                return  # the planner has not started it yet (start_delay_s)
            if self.state == "Idle" and self.hold is None:
                self.state = "Jog" if m.jog else "Run"
            tau = now - m.t0
            T = m.duration(self.accel)
            new = m.position(tau, self.accel)
            self._push_plunger(self.pos[2], new[2])
            self.pos = new
            if tau < T:
                return
            self.queue.pop(0)
            if m.decel or (self.hold == "stopping" and not self.queue):
                self._hold_complete()
                continue
            if self.queue:
                self.queue[0].t0 = m.t0 + T
        if self.state in ("Run", "Jog") and not self.queue:
            self.state = "Idle"

    def _hold_complete(self) -> None:
        """The hold's deceleration ended: Hold:0 (suspended), or Idle after a jog cancel."""
        if self.jog_cancel:
            self.queue = [m for m in self.queue if not m.jog]
            self.hold = None
            self.jog_cancel = False
            self.gc_pos = None  # the parser takes the machine position again
            self.state = "Idle"
            return
        self.hold = "done"
        self.state = "Hold:0"
        for m in self.queue:
            m.t0 = None

    def _push_plunger(self, z0: float, z1: float) -> None:
        s = self.syringe
        dz = (z1 - z0) * s.push_sign
        if dz <= 0:
            return
        s.pendant_ul += dz * s.ul_per_mm
        while s.pendant_ul >= s.detach_ul:
            s.pendant_ul -= s.detach_ul
            s.drops += 1
            s.drop_volumes_ul.append(s.detach_ul)
            self.barrier_until = time.monotonic() + self.barrier_s
            if self.on_drop:
                self.on_drop(s.detach_ul)

    # ------------------------------------------------------------ input
    def handle(self, data: bytes) -> None:
        """One write. Byte by byte (a UART): each real-time byte acts as it arrives, each line is
        parsed at its end. `batched_input` (a pseudo-terminal, as grbl-sim is fed): the serial
        interrupt flags the write's real-time bytes first, the main loop serves them in firmware
        order (status, hold/cancel, cycle start), then parses the write's lines."""
        flags = []
        for byte in data:
            b = bytes([byte])
            now = time.monotonic()
            if now < self.busy_until:
                continue  # a reset is re-initialising: the receive buffer is flushed after it
            if b == b"\x18":
                if now - self.alarm_t < self.alarm_window_s:
                    continue  # report_alarm_message's delay: this reset is discarded
                self._soft_reset()
                flags.clear()
                continue
            if self.alarm_silent:
                continue  # the critical-alarm loop: only a reset is heard
            if b in (b"?", b"!", b"~") or (b == b"\x85" and self.state == "Jog"):  # 0x85 cancels only a jog
                if not self.batched_input:
                    self._serve([b])
                elif b not in flags:
                    flags.append(b)
            elif byte >= 0x80:
                continue  # other real-time overrides (and 0x85 outside a jog) are accepted silently
            else:
                self.rx += b
                if not self.batched_input and b in (b"\n", b"\r"):
                    self._pump()
        self._serve(flags)
        self._pump()

    def _serve(self, flags: list) -> None:
        """protocol_exec_rt_system: the real-time flags in the firmware's order."""
        if b"?" in flags:
            self._status()
        if b"!" in flags or b"\x85" in flags:
            self._feed_hold()
        if b"~" in flags and b"!" not in flags:
            self._cycle_start()

    def _pump(self) -> None:
        """The main loop: parse complete lines unless a dwell, homing, hold or alarm blocks it."""
        while not self.alarm_silent and self.sync is None and self.hold != "done":
            m = re.search(rb"[\r\n]", self.rx)
            if m is None:
                return
            raw, self.rx = bytes(self.rx[:m.start()]), self.rx[m.end():]
            self._line(raw.decode(errors="replace"))

    def _feed_hold(self) -> None:
        """`!` (or 0x85 in a jog): decelerate at the acceleration, then Hold:0; a jog is cancelled."""
        if self.hold is not None or self.state in ("Alarm", "Check", "Home", "Sleep") or self.check_mode:
            return
        now = time.monotonic()
        m = self.queue[0] if self.queue else None
        active = m is not None and m.t0 is not None and now >= m.t0 and self.state in ("Run", "Jog")
        if not active:  # IDLE: the hold is complete at once; queued blocks wait for `~`
            self.hold = "done"
            self.state = "Hold:0"
            for q in self.queue:
                q.t0 = None
            return
        self.jog_cancel = self.state == "Jog"
        self.hold = "stopping"
        if not self.jog_cancel:
            self.state = "Hold:1"
        tau = now - m.t0
        T = m.duration(self.accel)
        if len(self.queue) == 1 and T - tau <= PREP_S:
            return  # the rest is in the segment buffer: it runs out as planned
        here = m.position(tau, self.accel)
        self._push_plunger(self.pos[2], here[2])
        self.pos = here
        v = m.speed(tau, self.accel)
        rest = math.dist(here, m.end)
        d = min(v * v / (2 * self.accel), rest)
        f = d / rest if rest else 0.0
        stop = tuple(a + (b - a) * f for a, b in zip(here, m.end))
        decel = Move(here, stop, v * 60.0, jog=m.jog, v0=v, decel=True, t0=now)
        remainder = [Move(stop, m.end, m.feed, jog=m.jog)] if d < rest else []
        self.queue[0:1] = [decel] + remainder
        for q in self.queue[1:]:
            q.t0 = None

    def _cycle_start(self) -> None:
        """`~`: resume a completed hold (or start queued blocks when idle); ignored while Hold:1."""
        if self.state == "Hold:0" or (self.state == "Idle" and self.hold is None):
            self.hold = None
            if self.queue:
                self.state = "Jog" if self.queue[0].jog else "Run"
                self.queue[0].t0 = time.monotonic()
            else:
                self.state = "Idle"

    def _soft_reset(self):
        self.advance()
        homing = self.sync is not None and self.sync["kind"] == "home"
        # a completed feed hold (Hold:0) is not motion: the real firmware resets it to Idle
        moving = homing or self.state in ("Run", "Jog", "Hold:1") and bool(self.queue)
        line_open = self.sync is not None  # a dwell waiting for motion: its line is answered ok
        if moving and self.queue:
            m = self.queue[0]
            if m.t0 is not None:
                self.pos = m.position(time.monotonic() - m.t0, self.accel)
        self.queue.clear()
        self.hold = None
        self.jog_cancel = False
        self.sync = None
        self.pos = self._steps(self.pos)  # the step counters: a stop mid-move ends on a whole step
        self.gc_pos = None
        was_silent = self.alarm_silent
        self.alarm_silent = False
        if moving:
            self.reply("ALARM:6" if homing else "ALARM:3")
            self.alarm_t = time.monotonic()
            self.locked = True
            return self._restart(delay=self.alarm_window_s, ok=line_open)
        self._restart(delay=0.0, ok=was_silent or line_open)

    def _restart(self, delay: float, ok: bool) -> None:
        """After mc_reset: the open line's ok, the banner, the unlock message if locked (after
        `delay`, report_alarm_message's pause); input meanwhile is lost with the flushed buffer."""
        self.queue.clear()
        self.hold = None
        self.sync = None
        self.rx.clear()
        self.check_mode = False
        self._reset_modal()
        self.wco_count = self.ovr_count = 0  # sys is cleared: the next report carries WCO
        self.busy_until = time.monotonic() + delay
        if ok:
            self.reply("ok", delay=delay)
        self.reply("\r\n" + BANNER, delay=delay)
        if self.locked:
            self.reply("[MSG:'$H'|'$X' to unlock]", delay=delay)
            self.state = "Alarm"
        else:
            self.state = "Idle"

    def _alarm(self, code: int) -> None:
        """ALARM:1/2: stop, lock, fall silent; the message follows after the 500 ms delay."""
        self.queue.clear()
        self.hold = None
        self.sync = None
        self.rx.clear()
        self.state = "Alarm"
        self.locked = True
        self.alarm_silent = True
        self.reply(f"ALARM:{code}")
        self.alarm_t = time.monotonic()
        self.reply("[MSG:Reset to continue]", delay=self.alarm_window_s)

    def _status(self):
        mask = int(float(self.settings[10]))
        pos = self.pos if mask & 1 else tuple(a - b for a, b in zip(self.pos, self.g92))
        m = self.queue[0] if self.queue else None
        running = m is not None and self.hold != "done" and self.state in ("Run", "Jog", "Hold:1") \
            and m.t0 is not None and time.monotonic() >= m.t0
        if running and m.decel:
            fs = _round(m.speed(time.monotonic() - m.t0, self.accel) * 60.0)
        else:
            fs = int(m.feed) if running else 0
        z = f"{pos[2]:.3f}"
        if self.garble_reports > 0:  # line noise: a doubled decimal point in Z
            self.garble_reports -= 1
            z = z.replace(".", "..", 1)
        report = f"<{self.state}|{'MPos' if mask & 1 else 'WPos'}:{pos[0]:.3f},{pos[1]:.3f},{z}"
        if mask & 2:
            report += f"|Bf:{15 - min(len(self.queue), 15)},{max(128 - len(self.rx), 0)}"
        report += f"|FS:{fs},0"
        pins = set(self.pins)
        if time.monotonic() < self.barrier_until:
            pins.add("P")
        if pins:
            report += "|Pn:" + "".join(p for p in "PXYZDRHS" if p in pins)
        busy = self.state not in ("Idle", "Alarm", "Check", "Sleep")
        # report.c's refresh counters: WCO every 10 (idle) / 30 (busy) reports, Ov on the next one
        if self.wco_count > 0:
            self.wco_count -= 1
            wco = False
        else:
            self.wco_count = 29 if busy else 9
            if self.ovr_count == 0:
                self.ovr_count = 1
            wco = True
        if self.ovr_count > 0:
            self.ovr_count -= 1
            ovr = False
        else:
            self.ovr_count = 19 if busy else 9
            ovr = True
        if wco:
            o = self.g92
            report += f"|WCO:{o[0]:.3f},{o[1]:.3f},{o[2]:.3f}"
        if ovr:
            report += "|Ov:100,100,100"
        self.reply(report + ">")

    # ------------------------------------------------------------ lines
    def _line(self, raw: str) -> None:
        """protocol_main_loop: spaces and comments removed, upper case; one ok/error per line."""
        line = re.sub(r"\([^)]*\)?|;.*", "", raw).replace(" ", "").replace("\t", "").upper()
        if not line:
            return self.reply("ok")
        if line.startswith("$"):
            code = self._dollar(line)
        elif self.state in ("Alarm", "Jog") or self.locked:
            code = E_LOCK  # G-code is locked out during an alarm or a jog
        else:
            code = self._gcode(line, jog=False)
        if code is not None:
            self.reply("ok" if code == 0 else f"error:{code}")

    def _idle_or_alarm(self) -> bool:
        return self.state in ("Idle", "Alarm") and not self.check_mode

    def _dollar(self, cmd: str) -> int | None:
        """system_execute_line: the status code (0: ok), or None when the reply comes later."""
        c = cmd[1:2]
        if cmd == "$":
            self.reply("[HLP:$$ $# $G $I $N $x=val $Nx=line $J=line $SLP $C $X $H ~ ! ? ctrl-x]")
            return 0
        if c == "J":
            if self.state not in ("Idle", "Jog") or self.check_mode:
                return E_IDLE
            if cmd[2:3] != "=":
                return E_STATEMENT
            return self._gcode(cmd[3:], jog=True)
        if c in ("$", "G", "C", "X"):
            if len(cmd) != 2:
                return E_STATEMENT
            if c == "$":
                if self.state.startswith(("Run", "Hold")):
                    return E_IDLE  # blocked during a cycle: it takes too long to print
                self.reply("\r\n".join(f"${k}={v}" for k, v in self.settings.items()))
            elif c == "G":
                self.reply(self._modes())
            elif c == "C":
                if self.check_mode:
                    self.reply("[MSG:Disabled]\r\nok")
                    self._soft_reset()
                    return None
                if self.state != "Idle":
                    return E_IDLE  # requires no alarm
                self.check_mode = True
                self.state = "Check"
                self.reply("[MSG:Enabled]")
            elif c == "X" and self.state == "Alarm":
                self.locked = False
                self.state = "Idle"
                self.reply("[MSG:Caution: Unlocked]")
            return 0
        if not self._idle_or_alarm():
            return E_IDLE
        if c == "#":
            if len(cmd) != 2:
                return E_STATEMENT
            z = "0.000,0.000,0.000"
            o = ",".join(f"{v:.3f}" for v in self.g92)
            self.reply("\r\n".join([f"[G{n}:{z}]" for n in range(54, 60)] + [f"[G28:{z}]", f"[G30:{z}]", f"[G92:{o}]",
                                                                          "[TLO:0.000]", f"[PRB:{z}:0]"]))
            return 0
        if c == "H":
            if self.settings[22] != "1":
                return E_DISABLED
            if len(cmd) != 2:
                return E_STATEMENT
            if "Z" in self.pins:  # seek ends at once on the active switch; then the pull-off at $24
                dwell = float(self.settings[27]) / (float(self.settings[24]) / 60.0)
            else:
                seek = float(self.settings[25]) / 60.0  # mm/s
                travel = max(float(self.settings[130 + i]) for i in range(3))
                dist = min(max(abs(v) for v in self.pos) + float(self.settings[27]), 1.5 * travel)
                dwell = 0.05 + dist / seek
            self.state = "Home"
            self.sync = {"kind": "home", "dwell_s": dwell}
            return None
        if c == "I":
            if len(cmd) != 2:
                return E_STATEMENT
            self.reply(f"[VER:1.1h.{self.build}:]\r\n[OPT:V,15,128]")
            return 0
        if c == "N" and len(cmd) == 2:
            self.reply("$N0=\r\n$N1=")
            return 0
        if cmd == "$SLP":
            return 0
        got = _read_float(cmd, 1)
        if got is None:
            return E_NUMBER
        key, i = got
        if cmd[i:i + 1] != "=":
            return E_STATEMENT
        got = _read_float(cmd, i + 1)
        if got is None:
            return E_NUMBER
        value, j = got
        if j != len(cmd) or key > 255:
            return E_STATEMENT
        return self._store_setting(int(key), value)

    def _store_setting(self, key: int, value: float) -> int:
        """settings_store_global_setting: the status code."""
        if value < 0:
            return E_NEGATIVE
        if key not in self.settings or key != int(key):
            return E_STATEMENT
        iv = int(value)
        if key == 0 and iv < 3:
            return E_PULSE
        if key == 20 and iv and self.settings[22] != "1":
            return E_SOFT  # soft limits need homing
        if key in _BOOLEAN_SETTINGS:
            self.settings[key] = "1" if iv else "0"
            if key == 22 and not iv:
                self.settings[20] = "0"  # homing off forces soft limits off
        elif key in _INTEGER_SETTINGS:
            self.settings[key] = str(iv)
        elif key in _ROUNDED_SETTINGS:
            self.settings[key] = str(_round(value))
        else:
            self.settings[key] = f"{value:.3f}"
        return 0

    def _modes(self) -> str:
        """report_gcode_modes."""
        return (f"[GC:{_MOTION_NAMES[self.motion]} G54 G17 G21 {'G90' if self.absolute else 'G91'} G94 "
                f"{self.spindle} {self.coolant} T{self.tool} F{_round(self.feed_rate)} S{_round(self.speed)}]")

    def _gc(self) -> tuple:
        """The parser's position: the last target as sent (unrounded), else the machine position."""
        return self.gc_pos if self.gc_pos is not None else self._last_end()

    def _steps(self, target) -> tuple:
        """A target rounded to whole steps per axis ($100-$102), as the planner does (lround)."""
        out = []
        for i, v in enumerate(target):
            spm = float(self.settings[100 + i])
            out.append(math.floor(v * spm + 0.5) / spm if spm > 0 else v)
        return tuple(out)

    def _soft_limit_ok(self, target) -> bool:
        if self.settings[20] != "1":
            return True
        for i, v in enumerate(target):
            travel = float(self.settings[130 + i])
            if v > 0 or v < -travel:
                return False
        return True

    def _parse(self, line: str):
        """gc_execute_line's step 1-2: the block's words, or a status code."""
        g = {}  # modal group -> value
        m_groups = {}
        values: dict[str, float] = {}
        axis_command = None
        i = 0
        while i < len(line):
            letter = line[i]
            if not "A" <= letter <= "Z":
                return E_LETTER
            got = _read_float(line, i + 1)
            if got is None:
                return E_NUMBER
            value, i = got
            iv = int(value)
            mantissa = round(100 * (value - iv))
            if letter == "G":
                if iv in (10, 28, 30, 92):
                    if mantissa == 0:
                        if axis_command:
                            return E_CONFLICT
                        axis_command = "non_modal"
                    group = "non_modal"
                    if iv in (28, 30, 92):
                        if mantissa not in (0, 10):
                            return E_UNSUPPORTED
                        code = iv + mantissa / 100
                        mantissa = 0
                    else:
                        code = iv
                elif iv in (4, 53):
                    group, code = "non_modal", iv
                elif iv in (0, 1, 2, 3, 38, 80):
                    if iv != 80:
                        if axis_command:
                            return E_CONFLICT
                        axis_command = "motion"
                    group, code = "motion", iv
                    if iv == 38:
                        if mantissa not in (20, 30, 40, 50):
                            return E_UNSUPPORTED
                        code, mantissa = 38 + mantissa / 100, 0
                elif iv in (17, 18, 19):
                    group, code = "plane", iv
                elif iv in (90, 91):
                    if mantissa == 0:
                        group, code = "distance", iv
                    else:
                        if mantissa != 10 or iv == 90:
                            return E_UNSUPPORTED
                        group, code, mantissa = "arc_distance", iv, 0
                elif iv in (93, 94):
                    group, code = "feed_mode", iv
                elif iv in (20, 21):
                    group, code = "units", iv
                elif iv == 40:
                    group, code = "cutter", iv
                elif iv in (43, 49):
                    if axis_command:
                        return E_CONFLICT
                    axis_command = "tlo"
                    if iv == 43 and mantissa != 10:
                        return E_UNSUPPORTED
                    group, code, mantissa = "tlo", iv, 0
                elif 54 <= iv <= 59:
                    group, code = "coord", iv
                elif iv == 61:
                    if mantissa:
                        return E_UNSUPPORTED
                    group, code = "control", iv
                else:
                    return E_UNSUPPORTED
                if mantissa > 0:
                    return E_NOT_INT
                if group in g:
                    return E_MODAL
                g[group] = code
            elif letter == "M":
                if mantissa > 0:
                    return E_NOT_INT
                if iv in (0, 1, 2, 30):
                    group = "flow"
                elif iv in (3, 4, 5):
                    group = "spindle"
                elif iv in (8, 9):
                    group = "coolant"
                else:
                    return E_UNSUPPORTED
                if group in m_groups:
                    return E_MODAL
                m_groups[group] = iv
            else:
                if letter not in "FIJKLNPRSTXYZ":
                    return E_UNSUPPORTED
                if letter == "T" and value > 255:
                    return E_MAX
                if letter in values:
                    return E_REPEATED
                if letter in "FNPTS" and value < 0:
                    return E_NEGATIVE
                values[letter] = value
        return g, m_groups, values, axis_command

    def _gcode(self, line: str, jog: bool) -> int | None:
        """gc_execute_line (and jog_execute for `$J=`): the status code, or None (answered later)."""
        parsed = self._parse(line)
        if isinstance(parsed, int):
            return parsed
        g, m_groups, values, axis_command = parsed
        axis = {k: v for k, v in values.items() if k in _AXES}
        if axis and not axis_command:
            axis_command = "motion"  # implicit: the current motion mode
        motion = g.get("motion", self.motion)
        absolute = {90: True, 91: False}.get(g.get("distance"), self.absolute)
        non_modal = g.get("non_modal")
        if jog:
            if "F" not in values:
                return E_FEED
            feed = values["F"]
        else:
            feed = values.get("F", self.feed_rate)
        if non_modal == 4 and "P" not in values:
            return E_VALUE_MISSING
        if non_modal == 92 and not axis:
            return E_NO_AXIS
        if non_modal == 53 and motion not in (0, 1):
            return E_G53
        used = set("NFST") if not jog else set("NF")
        if non_modal == 4:
            used.add("P")
        if non_modal == 10:
            used |= {"L", "P"}
        if motion == 80:
            if axis:
                return E_AXIS_EXIST
        elif axis_command == "motion" and not jog:
            if motion != 0 and feed == 0:
                return E_FEED
            if motion in (2, 3):
                if not axis:
                    return E_NO_AXIS
                if not set(axis) & {"X", "Y"}:
                    return E_NO_PLANE
                if "R" in values:
                    used.add("R")
                else:
                    if not set(values) & {"I", "J"}:
                        return E_NO_OFFSETS
                    used |= {"I", "J", "K"}
        if axis_command:
            used |= set(_AXES)
        if set(values) - used:
            return E_UNUSED
        if jog:
            if set(g) - {"distance", "units", "non_modal"} or m_groups or non_modal not in (None, 53):
                return E_JOG
            return self._jog(axis, absolute, non_modal == 53, feed)
        # ---- execute, in gc_execute_line's order
        self.feed_rate = feed
        if "S" in values:
            self.speed = values["S"]
        if "T" in values:
            self.tool = int(values["T"])
        if "spindle" in m_groups:
            self.spindle = f"M{m_groups['spindle']}"
        if "coolant" in m_groups:
            self.coolant = f"M{m_groups['coolant']}"
        if "distance" in g:
            self.absolute = absolute
        if non_modal == 4:
            if self.check_mode:
                return 0
            self.sync = {"kind": "dwell", "dwell_s": values["P"]}  # ok once the planner is empty + P s
            self._advance_sync(time.monotonic())
            return None
        if non_modal in (92, 92.1):
            cur = self._gc()
            off = list(self.g92)
            if non_modal == 92:
                for letter, val in axis.items():
                    i = _AXES.index(letter)
                    off[i] = cur[i] - val
            else:
                off = [0.0, 0.0, 0.0]
            self.g92 = tuple(off)
            self.wco_count = 0  # a changed offset is reported in the next status
            return 0
        self.motion = motion
        if axis_command != "motion" or not axis or motion == 80:
            return 0
        target = self._target(axis, absolute, non_modal == 53)
        if not self._soft_limit_ok(target):
            self._alarm(2)
            return None
        if self._hard_limit():
            return None
        self.gc_pos = target
        if self.check_mode:
            return 0
        rate = float(self.settings[112])
        speed = rate if motion == 0 else min(feed, rate)
        self._enqueue(Move(self._last_end(), self._steps(target), max(speed, MINIMUM_FEED_RATE)))
        if self.hold is None and self._started():
            self.state = "Run"
        return 0

    def _target(self, axis: dict, absolute: bool, machine: bool) -> tuple:
        """The block's target in machine coordinates (G92 offset, distance mode, G53)."""
        target = list(self._gc())
        base = list(target)
        for letter, val in axis.items():
            i = _AXES.index(letter)
            if machine:
                target[i] = val
            elif absolute:
                target[i] = val + self.g92[i]
            else:
                target[i] = base[i] + val
        return tuple(target)

    def _jog(self, axis: dict, absolute: bool, machine: bool, feed: float) -> int | None:
        # without axis words the parser's block target stays zero: the jog goes to machine zero
        target = self._target(axis, absolute, machine) if axis else (0.0, 0.0, 0.0)
        if not self._soft_limit_ok(target):
            return E_TRAVEL
        if self._hard_limit():
            return None
        feed = max(min(feed, float(self.settings[112])), MINIMUM_FEED_RATE)
        self.gc_pos = target
        self._enqueue(Move(self._last_end(), self._steps(target), feed, jog=True))
        if self.hold is None and self._started():
            self.state = "Jog"
        return 0

    def _last_end(self):
        return self.queue[-1].end if self.queue else self.pos

    def _hard_limit(self) -> bool:
        """The 'alarm' fault: a limit switch trips as the next move starts (ALARM:1, then silence)."""
        if "alarm" not in self.faults:
            return False
        self.faults.discard("alarm")
        self._alarm(1)
        return True

    def _started(self) -> bool:
        m = self.queue[0] if self.queue else None
        return m is not None and m.t0 is not None and time.monotonic() >= m.t0

    def _enqueue(self, move: Move) -> None:
        self.queue.append(move)
        if len(self.queue) == 1 and self.hold is None:
            move.t0 = time.monotonic() + self.start_delay_s
            if self.start_delay_s:
                self.state = "Idle"  # queued, not yet started: `?` says Idle after the ok
        if "disconnect" in self.faults and move.end[2] != move.start[2]:
            self.faults.discard("disconnect")  # one unplugging
            self.broken = True
