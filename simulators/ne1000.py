"""New Era NE-1000 syringe pump simulator (basic RS-232 mode, 9600 8N1).

Commands `[addr]<CMD>[args]\r`; replies `STX <addr:2><status>[data] ETX` with status I
(infusing), W (withdrawing), S (stopped), P (paused), T (timed pause), U (user wait), X (purging).
Alarms replace the status with `A?R` (reset), `A?S` (stall), `A?T` (safe-mode timeout),
`A?E` (program error), `A?O` (pumping program out of range); errors in the data: `?` (unknown
command), `?NA` (not applicable now), `?OOR` (out of range), `?COM` (invalid packet), `?IGN`
(ignored: a command arrived while a phase ran).

Safe mode: packets `STX <length> <data> <CRC-16> ETX` (CRC-16/XMODEM over the data); `SAF<n>`
(sent safe-framed, answered in the new mode's framing) enters it with an n-second watchdog (no valid packet for n s: the pump stops with A?T and sends
the alarm unasked), `SAF0` returns to basic mode; a packet with a bad CRC is answered ?COM.
"""

from __future__ import annotations

import binascii
import re
import time

from .base import DeviceSim

STX, ETX = b"\x02", b"\x03"
UNITS = {"UM": 1 / 60, "MM": 1000 / 60, "UH": 1 / 3600, "MH": 1000 / 3600}  # -> uL/s


class NE1000Sim(DeviceSim):
    terminator = b""

    def __init__(self, faults=None, address: int = 0, **kw):
        super().__init__(faults, **kw)
        self.address = address
        self.diameter_mm = 4.61
        self.rate_value, self.rate_units = 10.0, "UM"
        self.volume_ul = 0.0
        self.volume_units = "UL"
        self.direction = "INF"
        self.running_since: float | None = None
        self.infused_ul = 0.0
        self.withdrawn_ul = 0.0
        self.phase_ul = 0.0
        self.alarm: str | None = None
        self.buf = b""
        self.safe = False
        self.watchdog_s = 0.0
        self.last_packet = time.monotonic()

    @property
    def rate_ul_s(self) -> float:
        return self.rate_value * UNITS[self.rate_units]

    def advance(self) -> None:
        if self.safe and self.watchdog_s and time.monotonic() - self.last_packet > self.watchdog_s and not self.alarm:
            self._stop_pumping()
            self.alarm = "T"
            self._send()  # auto-alarm: the pump reports it unasked
        if self.running_since is None:
            return
        now = time.monotonic()
        if "stall" in self.faults:
            self.running_since = None
            self.alarm = "S"
            return
        moved = self.rate_ul_s * (now - self.running_since)
        target = self.volume_ul if self.volume_ul > 0 else float("inf")
        step = min(moved, target - self.phase_ul)
        self.phase_ul += step
        if self.direction == "INF":
            self.infused_ul += step
        else:
            self.withdrawn_ul += step
        self.running_since = now
        if self.phase_ul >= target - 1e-12:
            self.running_since = None

    def _status(self) -> str:
        if self.alarm:
            return "A?" + self.alarm
        if self.running_since is not None:
            return "I" if self.direction == "INF" else "W"
        return "S"

    def _stop_pumping(self) -> None:
        if self.running_since is not None:
            now = time.monotonic()
            moved = self.rate_ul_s * (now - self.running_since)
            self.infused_ul += moved if self.direction == "INF" else 0.0
            self.running_since = None

    def _send(self, data: str = "") -> None:
        body = f"{self.address:02d}{self._status()}{data}".encode()
        if self.safe:
            pkt = STX + bytes([len(body) + 4]) + body + binascii.crc_hqx(body, 0).to_bytes(2, "big") + ETX
        else:
            pkt = STX + body + ETX
        self.reply(pkt, terminate=False)

    def handle(self, data: bytes) -> None:
        self.buf += data
        while self.buf:
            if self.buf[:1] == STX:  # a safe-mode packet
                if len(self.buf) < 2 or len(self.buf) < 1 + self.buf[1]:
                    return  # wait for the rest
                n = self.buf[1]
                pkt, self.buf = self.buf[: 1 + n], self.buf[1 + n:]
                body, crc, etx = pkt[2:-3], pkt[-3:-1], pkt[-1:]
                if etx != ETX or int.from_bytes(crc, "big") != binascii.crc_hqx(body, 0):
                    self._send("?COM")
                    continue
                self.last_packet = time.monotonic()
                self._command(body.decode(errors="replace").strip().upper())
            elif b"\r" in self.buf:
                line, self.buf = self.buf.split(b"\r", 1)
                if self.safe:
                    continue  # plain text is ignored in safe mode
                self._command(line.decode(errors="replace").strip().upper())
            else:
                return

    def _command(self, text: str) -> None:
        if re.fullmatch(r"\d{0,2}", text):  # an address alone asks for the status
            if int(text or 0) == self.address:
                self._send()
            return
        m = re.fullmatch(r"(\d{0,2})\s*([A-Z]{3})\s*(.*)", text)
        if not m:
            return self._send("?")
        addr, cmd, arg = int(m.group(1) or 0), m.group(2), m.group(3).strip()
        if addr != self.address:
            return  # another pump on the bus
        if self.alarm and cmd not in ("STP", "VER"):
            if cmd == "RUN":
                return self._send("?NA")
        running = self.running_since is not None
        if cmd == "VER":
            return self._send("NE1000V3.934")
        if cmd == "SAF":
            if not arg:
                return self._send(f"{int(self.watchdog_s)}")
            v = _num(arg)
            if v is None or not 0 <= v <= 255:
                return self._send("?OOR")
            self.safe = v > 0  # the reply already uses the new mode's framing (as nesp-lib expects)
            self.watchdog_s = v
            self.last_packet = time.monotonic()
            return self._send()
        if cmd == "DIA":
            if not arg:
                return self._send(_fmt(self.diameter_mm))
            if running:
                return self._send("?NA")
            v = _num(arg)
            if v is None or not 0.1 <= v <= 50.0:
                return self._send("?OOR")
            self.diameter_mm = v
            return self._send()
        if cmd == "RAT":
            if not arg:
                return self._send(f"{_fmt(self.rate_value)}{self.rate_units}")
            mm = re.fullmatch(r"([\d.]+)\s*(UM|MM|UH|MH)?", arg)
            if not mm:
                return self._send("?")
            v = float(mm.group(1))
            units = mm.group(2) or self.rate_units
            if not 0 < v * UNITS[units] <= 2000:
                return self._send("?OOR")
            self.rate_value, self.rate_units = v, units
            return self._send()
        if cmd == "VOL":
            scale = 1000.0 if self.volume_units == "ML" else 1.0
            if not arg:
                return self._send(f"{_fmt(self.volume_ul / scale)}{self.volume_units}")
            if running:
                return self._send("?NA")
            if arg in ("UL", "ML"):  # VOL <volume units> selects the units of later VOL values
                self.volume_units = arg
                return self._send()
            v = _num(arg)
            if v is None or v < 0 or v > 9999:
                return self._send("?OOR")
            self.volume_ul = v * scale
            return self._send()
        if cmd == "DIR":
            if not arg:
                return self._send(self.direction)
            if arg not in ("INF", "WDR", "REV"):
                return self._send("?")
            self.direction = ("WDR" if self.direction == "INF" else "INF") if arg == "REV" else arg
            return self._send()
        if cmd == "RUN":
            if running:
                return self._send("?IGN")
            self.phase_ul = 0.0
            self.running_since = time.monotonic()
            if "disconnect" in self.faults:
                self.broken = True
            return self._send()
        if cmd == "STP":
            self.advance()
            self.running_since = None
            self.alarm = None
            return self._send()
        if self.alarm == "T":
            return self._send("?NA")
        if cmd == "DIS":
            scale = 1000.0 if self.volume_units == "ML" else 1.0
            return self._send(f"I{_fmt(self.infused_ul / scale)}W{_fmt(self.withdrawn_ul / scale)}{self.volume_units}")
        if cmd == "CLD":
            if arg == "INF":
                self.infused_ul = 0.0
            elif arg == "WDR":
                self.withdrawn_ul = 0.0
            else:
                return self._send("?")
            return self._send()
        return self._send("?")


def _fmt(v: float) -> str:
    """The pump's number format: at most 4 digits, always a decimal point (4.610, 60.00, 1500.)."""
    int_digits = len(str(int(abs(v))))
    out = f"{v:.{max(0, min(3, 4 - int_digits))}f}"
    return out if "." in out else out + "."


def _num(text: str):
    try:
        return float(text)
    except ValueError:
        return None
