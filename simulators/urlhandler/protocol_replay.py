"""pyserial handler for `replay://NAME`: a port that plays back a recorded exchange (simulators.replay)."""

from __future__ import annotations

import urllib.parse

from serial.serialutil import SerialException

from simulators import replay
from simulators.urlhandler._port import InProcessPort


class Serial(InProcessPort):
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

    poll_s = 0.001

    def _pending(self) -> int:
        return len(self.dev.rx)

    def _take(self, n: int) -> bytes:
        return self.dev.read(n)

    def _give(self, data: bytes) -> None:
        self.dev.write(data)

    def reset_input_buffer(self):
        self.dev.rx.clear()
