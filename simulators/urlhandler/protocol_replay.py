"""pyserial handler for `replay://NAME`: a port that plays back a recorded exchange (simulators.replay)."""

from __future__ import annotations

import time
import urllib.parse

from serial.serialutil import PortNotOpenError, SerialBase, SerialException

from simulators import replay


class Serial(SerialBase):
    """A serial port whose other end answers from a recorded (sent, answered) script."""

    def open(self):
        u = urllib.parse.urlparse(self._port or "")
        if u.scheme != "replay":
            raise SerialException(f"expected a replay:// URL, got {self._port!r}")
        try:
            self.dev = replay.Port(replay.get(u.netloc))
        except KeyError as exc:
            raise SerialException(str(exc)) from None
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
        return len(self.dev.rx)

    def read(self, size=1):
        if not self.is_open:
            raise PortNotOpenError()
        deadline = None if self._timeout is None else time.monotonic() + self._timeout
        buf = bytearray()
        while len(buf) < size:
            buf += self.dev.read(size - len(buf))
            if len(buf) >= size or (deadline is not None and time.monotonic() >= deadline):
                break
            time.sleep(0.001)
        return bytes(buf)

    def write(self, data):
        if not self.is_open:
            raise PortNotOpenError()
        self.dev.write(bytes(data))
        return len(data)

    def reset_input_buffer(self):
        self.dev.rx.clear()

    def reset_output_buffer(self):
        pass

    def flush(self):
        pass
