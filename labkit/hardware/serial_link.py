"""The serial layer every driver uses: one port, timeouts, framing, a TX/RX log.

Two locks, public through `transaction()` and `write()`: one reader at a time owns the replies
(a driver holds `transaction()` for a command and its reply), while any thread may write a
real-time byte (GRBL's `!`, 0x18) under the short write lock without waiting for that reader and
without stealing its replies. Input is read in chunks into a buffer (never a byte per call), and
the log file is opened once per connection.

Ports are opened with `serial.serial_for_url`, so the same driver talks to `/dev/ttyUSB0`,
`socket://host:port`, a pseudo-terminal, or an in-process simulator (`sim://grbl`, registered by
the `simulators` package). DTR and RTS are set low *before* opening: toggling DTR on open resets
Arduino-based boards (GRBL on an Uno), which would throw away the controller's state.
"""

from __future__ import annotations

import contextlib
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import serial

from ..errors import DeviceError
from .errors import IncompleteReply, LinkLost, ReplyTimeout


@dataclass
class LogEntry:
    t: float  # time.time()
    direction: str  # "TX" or "RX"
    data: bytes


@dataclass
class SerialLink:
    """A request/reply link to one device.

    Parameters
    ----------
    url : str
        Anything `serial.serial_for_url` accepts.
    name : str
        Device name used in error messages and the log.
    baudrate : int
    timeout_s : float
        Default read timeout for one reply.
    write_timeout_s : float
    log_path : Path, optional
        Also append the timestamped TX/RX log to this file.
    """

    url: str
    name: str = "device"
    baudrate: int = 115200
    timeout_s: float = 2.0
    write_timeout_s: float = 1.0
    log_path: Path | None = None
    log: list = field(default_factory=list)
    _port: serial.SerialBase | None = field(default=None, repr=False)
    _lock: threading.RLock = field(default_factory=threading.RLock, repr=False)  # the reader's
    _wlock: threading.Lock = field(default_factory=threading.Lock, repr=False)  # writes only
    _rx: bytearray = field(default_factory=bytearray, repr=False)
    _logf: object = field(default=None, repr=False)

    # ------------------------------------------------------------ open / close
    def open(self) -> "SerialLink":
        try:
            port = serial.serial_for_url(self.url, do_not_open=True, baudrate=self.baudrate,
                                         timeout=0.05, write_timeout=self.write_timeout_s)
            port.dtr = False  # keep an Arduino from resetting on open
            port.rts = False
            port.open()
        except (serial.SerialException, ValueError, OSError) as exc:
            raise LinkLost(f"{self.name}: cannot open {self.url} ({exc})") from None
        self._port = port
        self._rx.clear()
        if self.log_path and self._logf is None:
            self._logf = open(self.log_path, "a", buffering=1)  # line-buffered: one flush per entry
        return self

    def close(self) -> None:
        if self._logf is not None:
            self._logf.close()
            self._logf = None
        if self._port is not None:
            try:
                self._port.close()
            finally:
                self._port = None

    def reconnect(self, attempts: int = 3, wait_s: float = 0.5) -> None:
        """Close and reopen the port, retrying; raises DeviceError if the device stays away."""
        self.close()
        last = None
        for _ in range(attempts):
            try:
                self.open()
                return
            except DeviceError as exc:
                last = exc
                time.sleep(wait_s)
        raise LinkLost(f"{self.name}: reconnect to {self.url} failed after {attempts} attempts ({last})")

    @property
    def is_open(self) -> bool:
        return self._port is not None and self._port.is_open

    def __enter__(self):
        return self.open() if not self.is_open else self

    def __exit__(self, *exc):
        self.close()

    # ------------------------------------------------------------ I/O
    @contextlib.contextmanager
    def transaction(self):
        """Hold the reader's lock: a command and its replies are not interleaved with another's."""
        with self._lock:
            yield self

    def try_transaction(self) -> bool:
        """Take the reader's lock if nobody holds it (release with `end_transaction`)."""
        return self._lock.acquire(blocking=False)

    def end_transaction(self) -> None:
        self._lock.release()

    def _record(self, direction: str, data: bytes) -> None:
        entry = LogEntry(time.time(), direction, data)
        self.log.append(entry)
        if self._logf is not None:
            self._logf.write(f"{entry.t:.6f} {self.name} {direction} {data!r}\n")

    def _fill(self, port) -> bool:
        """Move what the port has (or one byte within the 50 ms port timeout) into the buffer."""
        try:
            n = port.in_waiting
            chunk = port.read(n if n else 1)
        except (serial.SerialException, OSError) as exc:
            raise LinkLost(f"{self.name}: connection lost on {self.url} ({exc})") from None
        self._rx += chunk
        return bool(chunk)

    def _need_port(self) -> serial.SerialBase:
        if self._port is None:
            raise LinkLost(f"{self.name}: port {self.url} is not open")
        return self._port

    def write(self, data: bytes) -> None:
        """Send bytes (no reply expected), e.g. a real-time command; safe from any thread."""
        with self._wlock:
            port = self._need_port()
            try:
                port.write(data)
                port.flush()
            except (serial.SerialException, serial.SerialTimeoutException, OSError) as exc:
                raise LinkLost(f"{self.name}: write to {self.url} failed ({exc})") from None
            self._record("TX", data)

    def read_until(self, terminator: bytes, timeout_s: float | None = None) -> bytes:
        """Read one framed reply ending in `terminator`; returns it without the terminator.

        A reply that does not end in the terminator within the timeout is an error, not data.
        """
        with self._lock:
            port = self._need_port()
            limit = self.timeout_s if timeout_s is None else timeout_s
            deadline = time.monotonic() + limit
            while True:
                i = self._rx.find(terminator)
                if i >= 0:
                    out = bytes(self._rx[: i + len(terminator)])
                    del self._rx[: i + len(terminator)]
                    self._record("RX", out)
                    return out[: -len(terminator)]
                got = self._fill(port)
                if not got and time.monotonic() > deadline:
                    if self._rx:
                        buf = bytes(self._rx)
                        self._rx.clear()
                        self._record("RX", buf)
                        raise IncompleteReply(f"{self.name}: incomplete reply {buf!r} (no {terminator!r} "
                                              f"within {limit} s)", partial=buf)
                    raise ReplyTimeout(f"{self.name}: no reply within {limit} s")

    def read_exact(self, n: int, timeout_s: float | None = None) -> bytes:
        """Read exactly `n` bytes (length-framed protocols); fewer within the timeout is an error."""
        with self._lock:
            port = self._need_port()
            limit = self.timeout_s if timeout_s is None else timeout_s
            deadline = time.monotonic() + limit
            while len(self._rx) < n:
                got = self._fill(port)
                if not got and len(self._rx) < n and time.monotonic() > deadline:
                    buf = bytes(self._rx)
                    self._rx.clear()
                    if buf:
                        self._record("RX", buf)
                    if buf:
                        raise IncompleteReply(f"{self.name}: {len(buf)} of {n} bytes within {limit} s ({buf!r})",
                                              partial=buf)
                    raise ReplyTimeout(f"{self.name}: no reply within {limit} s (0 of {n} bytes)")
            out = bytes(self._rx[:n])
            del self._rx[:n]
            self._record("RX", out)
            return out

    def read_available(self, wait_s: float = 0.0) -> bytes:
        """Whatever the device has sent (after waiting `wait_s`), buffered input included."""
        with self._lock:
            port = self._need_port()
            if wait_s:
                time.sleep(wait_s)
            try:
                n = port.in_waiting
                if n:
                    self._rx += port.read(n)
            except (serial.SerialException, OSError) as exc:
                raise LinkLost(f"{self.name}: connection lost on {self.url} ({exc})") from None
            data = bytes(self._rx)
            self._rx.clear()
            if data:
                self._record("RX", data)
            return data

    def drain(self) -> None:
        """Discard pending input."""
        with self._lock:
            self.read_available()

    def request(self, data: bytes, terminator: bytes, timeout_s: float | None = None) -> bytes:
        """Send a command and read its one framed reply, under the lock."""
        with self._lock:
            self.write(data)
            return self.read_until(terminator, timeout_s)
