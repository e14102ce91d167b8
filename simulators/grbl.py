"""GRBL 1.1h simulator driving a syringe plunger, byte for byte as the real firmware answers.

Follows the replies recorded from real firmware (tests/data/grbl-1.1h-transcripts.txt): `ok` or
`error:N` per line; `?` answers a status report with no `ok`; `!` feed hold, `~` resume, 0x18
soft reset (modal state back to G21 G90; a reset during motion raises ALARM:3 and locks until
`$X`), 0x85 jog cancel; `$J=` jogs past soft limits give error:15 while G-code moves alarm
(ALARM:2) and leave the firmware silent until a soft reset. Motion follows the commanded feed
with the `$120` acceleration, capped by `$110`.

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

    def __init__(self, faults=None, syringe: Syringe | None = None, on_drop=None, **kw):
        super().__init__(faults, **kw)
        self.settings = dict(DEFAULT_SETTINGS)
        self.syringe = syringe or Syringe()
        self.on_drop = on_drop
        self.pos = (0.0, 0.0, 0.0)
        self.queue: list[Move] = []
        self.state = "Idle"
        self.alarm_silent = False  # after ALARM:1/2 nothing is answered until 0x18
        self.locked = False  # alarm lock (needs $X)
        self.hold = False
        self.probe_latched = False
        self.line_buf = b""
        self._reset_modal()
        self.booted = time.monotonic()
        self.reply("\r\n" + BANNER)

    def _reset_modal(self):
        self.absolute = True
        self.feed_rate = 0.0

    # ------------------------------------------------------------ physics
    @property
    def accel(self) -> float:
        return float(self.settings[122])

    def advance(self) -> None:
        now = time.monotonic()
        while self.queue:
            m = self.queue[0]
            if self.hold or "stall" in self.faults:
                return  # held (progress kept in done_s) or a stalled motor: no progress
            if m.t0 is None:
                m.t0 = now - m.done_s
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
        dz = z1 - z0
        if dz <= 0:
            return
        s = self.syringe
        s.pendant_ul += dz * s.ul_per_mm
        while s.pendant_ul >= s.detach_ul:
            s.pendant_ul -= s.detach_ul
            s.drops += 1
            s.drop_volumes_ul.append(s.detach_ul)
            self.probe_latched = True
            if self.on_drop:
                self.on_drop(s.detach_ul)

    # ------------------------------------------------------------ input
    def handle(self, data: bytes) -> None:
        for byte in data:
            b = bytes([byte])
            if b == b"\x18":
                self._soft_reset()
                continue
            if self.alarm_silent:
                continue
            if b == b"?":
                self._status()
            elif b == b"!":
                if self.state in ("Run", "Jog"):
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
            elif byte >= 0x80:
                continue  # other real-time overrides are accepted silently
            elif b in (b"\n", b"\r"):
                line, self.line_buf = self.line_buf.decode(errors="replace"), b""
                if line.strip():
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
        moving = self.state in ("Run", "Jog", "Hold:0") and bool(self.queue)
        self.advance()
        self._freeze()
        self.queue.clear()
        self.hold = False
        self.line_buf = b""
        self._reset_modal()
        was_silent = self.alarm_silent
        self.alarm_silent = False
        if moving:
            self.reply("ALARM:3")
            self.locked = True
        if was_silent:
            self.reply("ok")
        self.reply("\r\n" + BANNER)
        if self.locked:
            self.reply("[MSG:'$H'|'$X' to unlock]")
            self.state = "Alarm"
        else:
            self.state = "Idle"

    def _status(self):
        x, y, z = self.pos
        fs = int(self.queue[0].feed) if (self.queue and not self.hold and self.state in ("Run", "Jog")) else 0
        pins = "P" if self.probe_latched else ""
        self.probe_latched = False
        report = f"<{self.state}|MPos:{x:.3f},{y:.3f},{z:.3f}|FS:{fs},0"
        if pins:
            report += f"|Pn:{pins}"
        self.reply(report + ">")

    # ------------------------------------------------------------ lines
    def _line(self, line: str) -> None:
        up = line.upper()
        if up.startswith("$"):
            return self._dollar(up)
        if self.locked:
            return self.reply("error:9")
        self._gcode(up)

    def _dollar(self, cmd: str) -> None:
        if cmd == "$I":
            return self.reply("[VER:1.1h.20190830:]\r\n[OPT:V,15,128]\r\nok")
        if cmd == "$$":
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

    def _targets(self, words, absolute: bool):
        target = list(self.queue[-1].end if self.queue else self.pos)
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
        feed = min(feed, float(self.settings[112]))
        self._enqueue(Move(self._last_end(), target, feed, jog=True))
        self.state = "Jog" if not self.hold else self.state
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
            self._enqueue(Move(self._last_end(), self._last_end(), 0.0, dwell_s=dwell or 0.0))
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
            self.queue.clear()
            self.state = "Alarm"
            self.locked = True
            self.alarm_silent = True
            return self.reply("ALARM:2\r\n[MSG:Reset to continue]")
        if self._hard_limit():
            return
        rate = float(self.settings[112])
        feed = rate if motion in (0, None) and not self.feed_rate else (rate if motion == 0 else min(self.feed_rate, rate))
        self._enqueue(Move(self._last_end(), target, feed))
        if not self.hold:
            self.state = "Run"
        self.reply("ok")

    def _hard_limit(self) -> bool:
        """The 'alarm' fault: a limit switch trips as the next move starts (ALARM:1, then silence)."""
        if "alarm" not in self.faults:
            return False
        self.faults.discard("alarm")
        self.queue.clear()
        self.state = "Alarm"
        self.locked = True
        self.alarm_silent = True
        self.reply("ALARM:1\r\n[MSG:Reset to continue]")
        return True

    def _enqueue(self, move: Move) -> None:
        self.queue.append(move)
        if len(self.queue) == 1 and not self.hold:
            move.t0 = time.monotonic()
        if "disconnect" in self.faults and move.end[2] != move.start[2]:
            self.faults.discard("disconnect")  # one unplugging
            self.broken = True
