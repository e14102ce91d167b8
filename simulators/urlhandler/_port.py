"""What the `sim://` and `replay://` pyserial handlers share: a port with no hardware lines and a
read that polls its other end until `size` bytes or the port's timeout."""

from __future__ import annotations

import abc
import time

from serial.serialutil import PortNotOpenError, SerialBase


class InProcessPort(SerialBase):
    """A pyserial port whose other end lives in this process. Subclasses open it and give
    `_pending()` (bytes waiting), `_take(n)` (up to n of them) and `_give(data)` (bytes written)."""

    poll_s = 0.0005  # how often a blocking read looks again, s

    def __new__(cls, *args, **kwargs):
        # io's C base class skips ABCMeta's instantiation check: do it here
        if cls.__abstractmethods__:
            raise TypeError(f"{cls.__name__} must implement {', '.join(sorted(cls.__abstractmethods__))}")
        return super().__new__(cls)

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

    # what each handler provides (abstract: a handler that lacks one cannot be instantiated)
    @abc.abstractmethod
    def _pending(self) -> int:
        """Bytes waiting to be read."""

    @abc.abstractmethod
    def _take(self, n: int) -> bytes:
        """Up to n waiting bytes (b"" if none)."""

    @abc.abstractmethod
    def _give(self, data: bytes) -> None:
        """Deliver bytes written to the port to its other end."""
