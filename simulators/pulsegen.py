"""BNC 575 / Quantum Composers 9520-style pulse/delay generator simulator (SCPI subset).

Lines end in CR LF; each command is answered `ok` or `?n` (1 prefix, 2 missing keyword, 3 bad
keyword, 4 missing parameter, 5 bad parameter, 6 query only, 7 no query form, 8 unavailable in
this state, 9 out of bounds); a query (ending in `?`) is answered with its value. Channel 0 is T0
(STAT, MOD, PER, TRIG:MOD, TRIG:EDG, TRIG:LEV); channels 1..n have STAT, WIDT, DEL, SYNC, POL,
OUTP:MODE. Configuration is refused (?8) while T0 is running.

Faults (simulators.base): `no_reply` here means a dead reply line (commands are still carried
out); `alarm`: the next arm trips an output alarm: T0 starts, the command is answered `?8` and
the LEDs pulse until switched off; `stall`: the command processor hangs for `stall_s` (input is
held, then carried out in order) and recovers; `disconnect`: the link breaks as the next command
is sent (that command is lost; reopening the port plugs it back in).
"""

from __future__ import annotations

import re
import time

from .base import DeviceSim

T0_KEYS = {"STAT": "0", "MOD": "NORM", "PER": "0.000133333", "TRIG:MOD": "DIS", "TRIG:EDG": "RIS", "TRIG:LEV": "2.5"}
CH_KEYS = {"STAT": "0", "WIDT": "0.00001", "DEL": "0", "SYNC": "T0", "POL": "NORM", "OUTP:MODE": "TTL"}
QUERY_ONLY = {"*IDN"}
ENUMS = {"MOD": {"NORM", "SING", "BURS", "DCYC"}, "TRIG:MOD": {"DIS", "TRIG"}, "TRIG:EDG": {"RIS", "FALL"},
         "POL": {"NORM", "COMP", "INV"}, "OUTP:MODE": {"TTL", "ADJ"}}
BOUNDS = {"PER": (100e-9, 5000.0), "WIDT": (10e-9, 999.0), "DEL": (-999.0, 999.0), "TRIG:LEV": (0.2, 15.0)}


class PulseGenSim(DeviceSim):
    obeys_when_silent = True

    def __init__(self, faults=None, channels: int = 4, stall_s: float = 2.5, **kw):
        super().__init__(faults, **kw)
        self.stall_s = stall_s
        self.stall_until: float | None = None
        self.held = b""
        self.t0 = dict(T0_KEYS)
        self.ch = {n: dict(CH_KEYS) for n in range(1, channels + 1)}
        self.buf = b""
        self.idn = "BNC,575-4,SIM0001,labkit-sim-1.0"

    @property
    def running(self) -> bool:
        return self.t0["STAT"] in ("1", "ON")

    def led_on(self, channel: int) -> bool:
        """True if that channel pulses (T0 running and the channel enabled)."""
        return self.running and self.ch[channel]["STAT"] in ("1", "ON")

    def advance(self) -> None:
        if self.stall_until is not None and time.monotonic() >= self.stall_until:
            self.stall_until = None
            self.faults.discard("stall")  # recovered
            held, self.held = self.held, b""
            self.handle(held)

    def handle(self, data: bytes) -> None:
        if "disconnect" in self.faults:  # the cable comes out as this command is sent (it is lost)
            self.faults.discard("disconnect")
            self.broken = True
            return
        if "stall" in self.faults:
            if self.stall_until is None:
                self.stall_until = time.monotonic() + self.stall_s
            self.held += data
            return
        self.buf += data
        while b"\n" in self.buf:
            line, self.buf = self.buf.split(b"\n", 1)
            text = line.decode(errors="replace").strip()
            if text:
                self.reply(self._command(text))

    def _command(self, text: str) -> str:
        if text.upper() == "*IDN?":
            return self.idn
        m = re.fullmatch(r":PULSE(\d*)(?::([A-Z:]+))?(\?)?(?:\s+(\S+))?", text.upper())
        if not m:
            return "?1"
        if m.group(1) == "":
            return "?2"
        n = int(m.group(1))
        key, query, arg = m.group(2), bool(m.group(3)), m.group(4)
        if key is None:
            return "?2"
        table = self.t0 if n == 0 else self.ch.get(n)
        if table is None:
            return "?3"
        key = {"STATE": "STAT", "WIDTH": "WIDT", "DELAY": "DEL", "PERIOD": "PER", "MODE": "MOD"}.get(key, key)
        if key not in table:
            return "?3"
        if query:
            return table[key] if arg is None else "?5"
        if arg is None:
            return "?4"
        if self.running and not (n == 0 and key == "STAT"):
            return "?8"
        if key == "STAT":
            if arg not in ("0", "1", "ON", "OFF"):
                return "?5"
            table[key] = "1" if arg in ("1", "ON") else "0"
            if n == 0 and table[key] == "1" and "alarm" in self.faults:
                self.faults.discard("alarm")
                return "?8"  # output alarm: running, and the arm answered as refused
            return "ok"
        if key in ENUMS:
            if arg not in ENUMS[key]:
                return "?5"
            table[key] = arg
            return "ok"
        if key == "SYNC":
            if not re.fullmatch(r"T0|CH[A-H]", arg):
                return "?5"
            table[key] = arg
            return "ok"
        try:
            v = float(arg)
        except ValueError:
            return "?5"
        lo, hi = BOUNDS.get(key, (-1e9, 1e9))
        if not lo <= v <= hi:
            return "?9"
        table[key] = f"{v:.9g}"
        return "ok"
