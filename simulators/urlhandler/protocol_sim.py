"""pyserial handler for `sim://KIND[/NAME][?fault=a,b&slow_s=0.5]`: a port wired to a simulator."""

from __future__ import annotations

import contextlib
import urllib.parse

import serial
from serial.serialutil import SerialException

import simulators
from simulators.base import LinkBroken
from simulators.urlhandler._port import InProcessPort


@contextlib.contextmanager
def _link():
    """A simulated cable pulled out reads to pyserial's caller as a disconnected device."""
    try:
        yield
    except LinkBroken as exc:
        raise SerialException(f"device disconnected ({exc})") from None


class Serial(InProcessPort):
    """A serial port whose other end is an in-process device simulator."""

    def open(self):
        if self._port is None:
            raise SerialException("port must be given, e.g. sim://grbl")
        u = urllib.parse.urlparse(self._port)
        if u.scheme != "sim":
            raise SerialException(f"expected a sim:// URL, got {self._port!r}")
        q = urllib.parse.parse_qs(u.query)
        faults = set(q.get("fault", [""])[0].split(",")) - {""}
        kw = {"slow_s": float(q["slow_s"][0])} if "slow_s" in q else {}
        name = u.path.strip("/") or None
        try:
            self.sim = simulators.instance(u.netloc, name, faults, **kw)
        except ValueError as exc:
            raise SerialException(str(exc)) from None
        if self.sim.broken:  # reopening a broken link = plugging the cable back in
            self.sim.broken = False
        self.is_open = True

    def _pending(self) -> int:
        with _link():
            return self.sim.in_waiting()

    def _take(self, n: int) -> bytes:
        with _link():
            return self.sim.read(n)

    def _give(self, data: bytes) -> None:
        with _link():
            self.sim.feed(data)

    def reset_input_buffer(self):
        self.sim.clear_output()


serial  # the handler module is found by pyserial through serial.protocol_handler_packages
