"""What the `sim://` and `replay://` pyserial handlers share: a port with no hardware lines and a
read that polls its other end until `size` bytes or the port's timeout."""

from __future__ import annotations

import time

from serial.serialutil import PortNotOpenError, SerialBase


class InProcessPort(SerialBase):
    """A pyserial port whose other end lives in this process. Subclasses open it and give
    `_pending()` (bytes waiting), `_take(n)` (up to n of them) and `_give(data)` (bytes written)."""

    poll_s = 0.0005  # how often a blocking read looks again, s

    def close(self):
        self.is_open = False

    # no modem lines, baud rates or breaks to set on an in-process port
    def _reconfigure_port(self):
        pass

    def _update_dtr_state(self):
        pass

    def _update_rts_state(self):
        pass

    def _update_break_state(self):
        pass

    def _check_open(self) -> None:
        if not self.is_open:
            raise PortNotOpenError()

    @property
    def in_waiting(self):
        self._check_open()
        return self._pending()

    def read(self, size=1):
        self._check_open()
        deadline = None if self._timeout is None else time.monotonic() + self._timeout
        buf = bytearray()
        while len(buf) < size:
            buf += self._take(size - len(buf))
            if len(buf) >= size or (deadline is not None and time.monotonic() >= deadline):
                break
            time.sleep(self.poll_s)
        return bytes(buf)

    def write(self, data):
        self._check_open()
        self._give(bytes(data))
        return len(data)

    def reset_output_buffer(self):
        pass

    def flush(self):
        pass

    # subclasses
    def _pending(self) -> int:
        raise NotImplementedError

    def _take(self, n: int) -> bytes:
        raise NotImplementedError

    def _give(self, data: bytes) -> None:
        raise NotImplementedError

