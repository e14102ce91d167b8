"""GRBL 1.1h simulator driving a syringe plunger, byte for byte as the real firmware answers.

Follows the replies recorded from real firmware (tests/data/grbl-1.1h-transcripts.txt): `ok` or
`error:N` per line; `?` answers a status report with no `ok`; `!` feed hold, `~` resume, 0x18
soft reset (modal state back to G21 G90), 0x85 jog cancel; `$J=` jogs past soft limits give
error:15 while G-code moves alarm (ALARM:2) and leave the firmware silent until a soft reset.
Motion follows the commanded feed with the `$120` acceleration, capped by `$110` and never
slower than MINIMUM_FEED_RATE (1 mm/min); targets are rounded to whole steps (`$100`-`$102`)
from the parser's unrounded position, as the planner rounds them.

Timing and state as the 1.1h firmware has them (DESIGN.md section 4):
- status reports follow `$10` (bit 0: MPos, else WPos; bit 1: `Bf:`), carry `WCO:` every 10
  (idle) or 30 (busy) reports and `Ov:` on the report after it and then every 10/20; `Pn:` is
  the live level of the probe input (the light barrier: blocked for `barrier_s` after a drop
  detaches, as a pulse-stretching light-barrier module holds it);
- after ALARM:N it waits `alarm_window_s` (500 ms; longer on a loaded host; a reset meanwhile
  is discarded), then `[MSG:Reset to continue]` for ALARM:1/2; a reset in motion answers
  ALARM:3 and its banner ~1 s later and locks;
  a reset in a completed feed hold gives Idle;
- a dwell `G4 Pn` is answered once all earlier motion is done and n s have passed (later lines
  wait in the serial buffer); G-code during a jog is error:9;
- `$22=1` at power-up starts in Alarm; `$H` homes (error:5 with homing off; MPos = -$27 after
  it); `$20=1` without homing is error:10; `$#`, `$N`, `$C` answer data;
- `start_delay_s` (default 0) delays the planner's start of a move queued while idle: `?`
  then answers Idle although `ok` came, the race the real firmware shows 0-2 times in 30 moves;
- `garble_reports` (default 0): that many of the next status reports arrive garbled (a doubled
  decimal point, `0..068`, as line noise on the real link gave).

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
_BOOLEAN_SETTINGS = {2, 3, 4, 5, 6, 13, 20, 21, 22, 23, 32}
_AXES = "XYZ"


@dataclass
class Move:
    start: tuple
    end: tuple
    feed: float  # mm/min
    jog: bool = False
    dwell_s: float = 0.0
    t0: float | None = None  # start time, set when it becomes active
    done_s: float = 0.0  # progress time already spent (for holds)

    def duration(self, accel: float) -> float:
        if self.dwell_s:
            return self.dwell_s
        d = math.dist(self.start, self.end)
        v = self.feed / 60.0
        if d == 0 or v == 0:
            return 0.0
        t_acc = v / accel
        if accel * t_acc ** 2 >= d:  # triangle profile
            return 2 * math.sqrt(d / accel)
        return d / v + t_acc

    def position(self, tau: float, accel: float) -> tuple:
        d = math.dist(self.start, self.end)
        if self.dwell_s or d == 0:
            return self.end if tau >= self.duration(accel) else self.start
        v = self.feed / 60.0
        T = self.duration(accel)
        tau = min(max(tau, 0.0), T)
        t_acc = v / accel
        if accel * t_acc ** 2 >= d:
            half = T / 2
            s = 0.5 * accel * tau ** 2 if tau <= half else d - 0.5 * accel * (T - tau) ** 2
        else:
            if tau < t_acc:
                s = 0.5 * accel * tau ** 2
            elif tau < T - t_acc:
                s = 0.5 * accel * t_acc ** 2 + v * (tau - t_acc)
            else:
                s = d - 0.5 * accel * (T - tau) ** 2
        f = s / d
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
    """See the module docstring. `on_drop(volume_ul)` is called when a drop detaches."""

    def __init__(self, faults=None, syringe: Syringe | None = None, on_drop=None, settings: dict | None = None,
                 start_delay_s: float = 0.0, barrier_s: float = 0.25, alarm_window_s: float = 0.5,
                 garble_reports: int = 0, **kw):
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
        self.pos = (0.0, 0.0, 0.0)
        self.gc_pos = None  # the parser's position (unrounded targets); None: the machine position
        self.g92 = (0.0, 0.0, 0.0)  # work coordinate offset (G92), reported as WCO
        self.queue: list[Move] = []
        self.state = "Idle"
        self.alarm_silent = False  # after ALARM:1/2 nothing is answered until 0x18
        self.alarm_t = -1e9  # when the last ALARM:N was printed (resets within 500 ms are discarded)
        self.locked = False  # alarm lock (needs $X or $H)
        self.hold = False
        self.check_mode = False
        self.barrier_until = -1.0  # probe pin blocked until then (monotonic s)
        self.line_buf = b""
        self.waiting: list[str] = []  # lines held in the serial buffer while a dwell or homing runs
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
        self.absolute = True
        self.feed_rate = 0.0

    # ------------------------------------------------------------ physics
    @property
    def accel(self) -> float:
        return float(self.settings[122])

    def advance(self) -> None:
        now = time.monotonic()
        self._advance_motion(now)
        self._advance_sync(now)

    def _advance_sync(self, now: float) -> None:
        """Answer a dwell or homing cycle once due, then parse the lines that waited behind it."""
        while self.sync is not None and not self.queue and not self.hold:
            if self.sync.get("t_start") is None:
                self.sync["t_start"] = now
            if now - self.sync["t_start"] < self.sync["dwell_s"]:
                return
            done, self.sync = self.sync, None
            if done["kind"] == "home":
                pulloff = float(self.settings[27])
                self.pos = tuple(-pulloff for _ in range(3))
                self.gc_pos = None
                self.locked = False
                self.state = "Idle"
            self.reply("ok")
            while self.waiting and self.sync is None and not self.alarm_silent:
                self._line(self.waiting.pop(0))

    def _advance_motion(self, now: float) -> None:
        while self.queue:
            m = self.queue[0]
            if self.hold or "stall" in self.faults:
                return  # held (progress kept in done_s) or a stalled motor: no progress
            if m.t0 is None:
                m.t0 = now - m.done_s
            if now < m.t0:
                return  # the planner has not started it yet (start_delay_s)
            if self.state == "Idle":
                self.state = "Jog" if m.jog else "Run"
            tau = now - m.t0
            T = m.duration(self.accel)
            new = m.position(tau, self.accel)
            self._push_plunger(self.pos[2], new[2])
            self.pos = new
            if tau < T:
                return
            self.queue.pop(0)
            nxt = self.queue[0] if self.queue else None
            if nxt is not None:
                nxt.t0 = m.t0 + T
        if self.state in ("Run", "Jog") and not self.queue:
            self.state = "Idle"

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
        for byte in data:
            b = bytes([byte])
            if b == b"\x18":
                if time.monotonic() - self.alarm_t < self.alarm_window_s:
                    continue  # report_alarm_message's delay: this reset is discarded
                self._soft_reset()
                continue
            if self.alarm_silent:
                continue
            if b == b"?":
                self._status()
            elif b == b"!":
                if self.state in ("Run", "Jog") or (self.state == "Idle" and self.queue):
                    self._freeze()
                    self.hold = True
                    self.state = "Hold:0"
            elif b == b"~":
                if self.hold:
                    self.hold = False
                    self.state = "Run" if self.queue else "Idle"
                    if self.queue:
                        self.queue[0].t0 = None
            elif b == b"\x85":
                if self.state == "Jog":
                    self._freeze()
                    self.queue = [m for m in self.queue if not m.jog]
                    self.state = "Idle"
                    self.gc_pos = None  # the parser takes the machine position again
            elif byte >= 0x80:
                continue  # other real-time overrides are accepted silently
            elif b in (b"\n", b"\r"):
                line, self.line_buf = self.line_buf.decode(errors="replace"), b""
                if line.strip():
                    if self.sync is not None:
                        self.waiting.append(line.strip())  # GRBL parses nothing during a dwell/homing
                    else:
                        self._line(line.strip())
            else:
                self.line_buf += b

    def _freeze(self):
        """Stop where we are now (hold): keep the rest of the current move."""
        if self.queue:
            m = self.queue[0]
            if m.t0 is not None:
                m.done_s = time.monotonic() - m.t0
                m.t0 = None

    def _soft_reset(self):
        self.advance()
        homing = self.sync is not None and self.sync["kind"] == "home"
        # a completed feed hold (Hold:0) is not motion: the real firmware resets it to Idle
        moving = homing or (self.state in ("Run", "Jog") and bool(self.queue) and not self.hold)
        self._freeze()
        self.queue.clear()
        self.hold = False
        self.line_buf = b""
        self.waiting.clear()
        self.sync = None
        self._reset_modal()
        self.pos = self._steps(self.pos)  # the step counters: a stop mid-move ends on a whole step
        self.gc_pos = None
        was_silent = self.alarm_silent
        self.alarm_silent = False
        delay = 0.0
        if moving:
            self.reply("ALARM:6" if homing else "ALARM:3")
            self.alarm_t = time.monotonic()
            self.locked = True
            delay = 1.0  # the banner comes about 1 s after a reset in motion
        if was_silent:
            self.reply("ok")
        self.reply("\r\n" + BANNER, delay=delay)
        if self.locked:
            self.reply("[MSG:'$H'|'$X' to unlock]", delay=delay)
            self.state = "Alarm"
        else:
            self.state = "Idle"

    def _alarm(self, code: int) -> None:
        """ALARM:1/2: stop, lock, fall silent; the message follows after the 500 ms delay."""
        self.queue.clear()
        self.sync = None
        self.waiting.clear()
        self.state = "Alarm"
        self.locked = True
        self.alarm_silent = True
        self.reply(f"ALARM:{code}")
        self.alarm_t = time.monotonic()
        self.reply("[MSG:Reset to continue]", delay=self.alarm_window_s)

    def _status(self):
        mask = int(float(self.settings[10]))
        pos = self.pos if mask & 1 else tuple(a - b for a, b in zip(self.pos, self.g92))
        running = self.queue and not self.hold and self.state in ("Run", "Jog") and self.queue[0].t0 is not None \
            and time.monotonic() >= self.queue[0].t0
        fs = int(self.queue[0].feed) if running else 0
        z = f"{pos[2]:.3f}"
        if self.garble_reports > 0:  # line noise: a doubled decimal point in Z
            self.garble_reports -= 1
            z = z.replace(".", "..", 1)
        report = f"<{self.state}|{'MPos' if mask & 1 else 'WPos'}:{pos[0]:.3f},{pos[1]:.3f},{z}"
        if mask & 2:
            report += f"|Bf:{15 - min(len(self.queue), 15)},128"
        report += f"|FS:{fs},0"
        if time.monotonic() < self.barrier_until:
            report += "|Pn:P"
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
    def _line(self, line: str) -> None:
        up = line.upper()
        if up.startswith("$"):
            return self._dollar(up)
        if self.locked or self.state == "Jog":
            return self.reply("error:9")  # G-code is locked out during an alarm or a jog
        self._gcode(up)

    def _dollar(self, cmd: str) -> None:
        if cmd == "$I":
            return self.reply("[VER:1.1h.20190830:]\r\n[OPT:V,15,128]\r\nok")
        if cmd == "$$":
            if self.state in ("Run", "Hold:0", "Hold:1"):
                return self.reply("error:8")
            body = "\r\n".join(f"${k}={v}" for k, v in self.settings.items())
            return self.reply(body + "\r\nok")
        if cmd == "$G":
            mode = "G90" if self.absolute else "G91"
            return self.reply(f"[GC:G0 G54 G17 G21 {mode} G94 M5 M9 T0 F{self.feed_rate:g} S0]\r\nok")
        if cmd == "$X":
            if self.locked:
                self.locked = False
                self.state = "Idle"
                return self.reply("[MSG:Caution: Unlocked]\r\nok")
            return self.reply("ok")
        if cmd == "$C":
            if self.check_mode:
                self.check_mode = False
                self.reply("[MSG:Disabled]\r\nok")
                return self._soft_reset()
            if self.state != "Idle":
                return self.reply("error:8")
            self.check_mode = True
            self.state = "Check"
            return self.reply("[MSG:Enabled]\r\nok")
        idle = self.state in ("Idle", "Alarm", "Check")
        if cmd == "$#":
            if not idle:
                return self.reply("error:8")
            z = "0.000,0.000,0.000"
            o = ",".join(f"{v:.3f}" for v in self.g92)
            lines = [f"[G{n}:{z}]" for n in range(54, 60)] + [f"[G28:{z}]", f"[G30:{z}]", f"[G92:{o}]",
                                                              "[TLO:0.000]", f"[PRB:{z}:0]"]
            return self.reply("\r\n".join(lines) + "\r\nok")
        if cmd == "$N":
            if not idle:
                return self.reply("error:8")
            return self.reply("$N0=\r\n$N1=\r\nok")
        if cmd == "$H":
            if self.settings[22] != "1":
                return self.reply("error:5")
            if not idle:
                return self.reply("error:8")
            seek = float(self.settings[25]) / 60.0  # mm/s
            travel = max(float(self.settings[130 + i]) for i in range(3))
            dist = min(max(abs(v) for v in self.pos) + float(self.settings[27]), 1.5 * travel)
            self.state = "Home"
            self.sync = {"kind": "home", "dwell_s": 0.05 + dist / seek}
            return
        if cmd == "$":
            return self.reply("[HLP:$$ $# $G $I $N $x=val $Nx=line $J=line $SLP $C $X $H ~ ! ? ctrl-x]\r\nok")
        if cmd.startswith("$J="):
            if self.locked:
                return self.reply("error:9")
            return self._jog(cmd[3:])
        m = re.fullmatch(r"\$(\d+)=(.*)", cmd)
        if m:
            key, val = int(m.group(1)), m.group(2)
            if self.state not in ("Idle", "Alarm"):
                return self.reply("error:8")
            if key not in self.settings:
                return self.reply("error:3")
            try:
                num = float(val)
            except ValueError:
                return self.reply("error:2")
            if num < 0:
                return self.reply("error:4")
            if key == 20 and int(num) and self.settings[22] != "1":
                return self.reply("error:10")  # soft limits need homing
            if key in _BOOLEAN_SETTINGS:
                num = int(num)
                self.settings[key] = str(num)
            else:
                self.settings[key] = f"{num:.3f}"
            return self.reply("ok")
        return self.reply("error:3")

    def _words(self, text: str):
        words = re.findall(r"([A-Z])([-+]?\d*\.?\d+)", text.replace(" ", ""))
        rest = re.sub(r"([A-Z])([-+]?\d*\.?\d+)", "", text.replace(" ", ""))
        return words, rest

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

    def _targets(self, words, absolute: bool):
        target = list(self._gc())
        base = list(target)
        seen = set()
        for letter, val in words:
            if letter in _AXES:
                if letter in seen:
                    return None, "error:25"
                seen.add(letter)
                i = _AXES.index(letter)
                target[i] = float(val) if absolute else base[i] + float(val)
        return tuple(target), None

    def _soft_limit_ok(self, target) -> bool:
        if self.settings[20] != "1":
            return True
        for i, v in enumerate(target):
            travel = float(self.settings[130 + i])
            if v > 0 or v < -travel:
                return False
        return True

    def _jog(self, text: str) -> None:
        words, rest = self._words(text)
        if rest:
            return self.reply("error:20")
        absolute = self.absolute
        feed = None
        axis_words = []
        for letter, val in words:
            if letter == "G":
                if val in ("90", "90.0"):
                    absolute = True
                elif val in ("91", "91.0"):
                    absolute = False
                elif val not in ("21", "21.0", "53"):
                    return self.reply("error:20")
            elif letter == "F":
                feed = float(val)
            else:
                axis_words.append((letter, val))
        if not feed:
            return self.reply("error:22")
        target, err = self._targets(axis_words, absolute)
        if err:
            return self.reply(err)
        if not self._soft_limit_ok(target):
            return self.reply("error:15")
        if self._hard_limit():
            return
        feed = max(min(feed, float(self.settings[112])), MINIMUM_FEED_RATE)
        self.gc_pos = target
        self._enqueue(Move(self._last_end(), self._steps(target), feed, jog=True))
        if not self.hold and self._started():
            self.state = "Jog"
        self.reply("ok")

    def _last_end(self):
        return self.queue[-1].end if self.queue else self.pos

    def _gcode(self, text: str) -> None:
        words, rest = self._words(text)
        if rest:
            return self.reply("error:20")
        motion = None
        dwell = None
        axis_words = []
        feed = None
        letters = [w[0] for w in words]
        for letter, val in words:
            if letter == "G":
                g = float(val)
                if g in (0, 1, 2, 3):
                    motion = int(g)
                elif g == 4:
                    motion = 4
                elif g == 92:
                    motion = 92
                elif g == 90:
                    self.absolute = True
                elif g == 91:
                    self.absolute = False
                elif g in (20, 21, 54, 17, 94):
                    pass
                else:
                    return self.reply("error:20")
            elif letter == "M":
                if val in ("3", "4"):
                    continue
            elif letter == "F":
                feed = float(val)
            elif letter == "P":
                dwell = float(val)
            elif letter in _AXES:
                axis_words.append((letter, val))
            elif letter == "S":
                pass
            else:
                return self.reply("error:20")
        if len(set(letters) & set(_AXES)) != len([l for l in letters if l in _AXES]):
            return self.reply("error:25")
        if feed is not None:
            if feed <= 0 and motion in (1, 2, 3):
                return self.reply("error:22")
            self.feed_rate = feed
        if motion == 4:
            if dwell is None:
                return self.reply("error:28")
            self.sync = {"kind": "dwell", "dwell_s": dwell}  # ok once the planner is empty + dwell
            return self.advance()
        if motion == 92:
            cur = self._gc()
            off = list(self.g92)
            for letter, val in axis_words:
                i = _AXES.index(letter)
                off[i] = cur[i] - float(val)
            self.g92 = tuple(off)
            self.wco_count = 0  # a changed offset is reported in the next status
            return self.reply("ok")
        if motion in (2, 3):
            return self.reply("error:22" if not self.feed_rate else "error:26")
        if not axis_words:
            return self.reply("ok")
        if motion == 1 and not self.feed_rate:
            return self.reply("error:22")
        target, err = self._targets(axis_words, self.absolute)
        if err:
            return self.reply(err)
        if not self._soft_limit_ok(target):
            return self._alarm(2)
        if self._hard_limit():
            return
        self.gc_pos = target
        if self.check_mode:
            return self.reply("ok")
        rate = float(self.settings[112])
        feed = rate if motion in (0, None) and not self.feed_rate else (rate if motion == 0 else min(self.feed_rate, rate))
        self._enqueue(Move(self._last_end(), self._steps(target), max(feed, MINIMUM_FEED_RATE)))
        if not self.hold and self._started():
            self.state = "Run"
        self.reply("ok")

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
        if len(self.queue) == 1 and not self.hold:
            move.t0 = time.monotonic() + self.start_delay_s
            if self.start_delay_s:
                self.state = "Idle"  # queued, not yet started: `?` says Idle after the ok
        if "disconnect" in self.faults and move.end[2] != move.start[2]:
            self.faults.discard("disconnect")  # one unplugging
            self.broken = True
