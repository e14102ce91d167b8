"""pyserial handler for `sim://KIND[/NAME][?fault=a,b&slow_s=0.5]`: a port wired to a simulator."""

from __future__ import annotations

import time
import urllib.parse

import serial
from serial.serialutil import PortNotOpenError, SerialBase, SerialException

import simulators
from simulators.base import LinkBroken


class Serial(SerialBase):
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

    def close(self):
        self.is_open = False

    def _reconfigure_port(self):
        pass

    def _update_dtr_state(self):
        pass

    def _update_rts_state(self):
        pass

    def _update_break_state(self):
        pass

    @property
    def in_waiting(self):
        if not self.is_open:
            raise PortNotOpenError()
        try:
            return self.sim.in_waiting()
        except LinkBroken as exc:
            raise SerialException(f"device disconnected ({exc})") from None

    def read(self, size=1):
        if not self.is_open:
            raise PortNotOpenError()
        deadline = None if self._timeout is None else time.monotonic() + self._timeout
        buf = bytearray()
        while len(buf) < size:
            try:
                buf += self.sim.read(size - len(buf))
            except LinkBroken as exc:
                raise SerialException(f"device disconnected ({exc})") from None
            if len(buf) >= size or (deadline is not None and time.monotonic() >= deadline):
                break
            time.sleep(0.0005)
        return bytes(buf)

    def write(self, data):
        if not self.is_open:
            raise PortNotOpenError()
        try:
            self.sim.feed(bytes(data))
        except LinkBroken as exc:
            raise SerialException(f"device disconnected ({exc})") from None
        return len(data)

    def reset_input_buffer(self):
        self.sim.clear_output()

    def reset_output_buffer(self):
        pass

    def flush(self):
        pass


serial  # the handler module is found by pyserial through serial.protocol_handler_packages
