"""The serial layer every driver uses: one port, one lock, timeouts, framing, a TX/RX log.

Ports are opened with `serial.serial_for_url`, so the same driver talks to `/dev/ttyUSB0`,
`socket://host:port`, a pseudo-terminal, or an in-process simulator (`sim://grbl`, registered by
the `simulators` package). DTR and RTS are set low *before* opening: toggling DTR on open resets
Arduino-based boards (GRBL on an Uno), which would throw away the controller's state.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import serial

from ..errors import DeviceError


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
    _lock: threading.RLock = field(default_factory=threading.RLock, repr=False)

    # ------------------------------------------------------------ open / close
    def open(self) -> "SerialLink":
        try:
            port = serial.serial_for_url(self.url, do_not_open=True, baudrate=self.baudrate,
                                         timeout=0.05, write_timeout=self.write_timeout_s)
            port.dtr = False  # keep an Arduino from resetting on open
            port.rts = False
            port.open()
        except (serial.SerialException, ValueError, OSError) as exc:
            raise DeviceError(f"{self.name}: cannot open {self.url} ({exc})") from None
        self._port = port
        return self

    def close(self) -> None:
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
        raise DeviceError(f"{self.name}: reconnect to {self.url} failed after {attempts} attempts ({last})")

    @property
    def is_open(self) -> bool:
        return self._port is not None and self._port.is_open

    def __enter__(self):
        return self.open() if not self.is_open else self

    def __exit__(self, *exc):
        self.close()

    # ------------------------------------------------------------ I/O
    def _record(self, direction: str, data: bytes) -> None:
        entry = LogEntry(time.time(), direction, data)
        self.log.append(entry)
        if self.log_path:
            with open(self.log_path, "a") as f:
                f.write(f"{entry.t:.6f} {self.name} {direction} {data!r}\n")

    def _need_port(self) -> serial.SerialBase:
        if self._port is None:
            raise DeviceError(f"{self.name}: port {self.url} is not open")
        return self._port

    def write(self, data: bytes) -> None:
        """Send bytes (no reply expected), e.g. a real-time command."""
        with self._lock:
            port = self._need_port()
            try:
                port.write(data)
                port.flush()
            except (serial.SerialException, serial.SerialTimeoutException, OSError) as exc:
                raise DeviceError(f"{self.name}: write to {self.url} failed ({exc})") from None
            self._record("TX", data)

    def read_until(self, terminator: bytes, timeout_s: float | None = None) -> bytes:
        """Read one framed reply ending in `terminator`; returns it without the terminator.

        A reply that does not end in the terminator within the timeout is an error, not data.
        """
        with self._lock:
            port = self._need_port()
            deadline = time.monotonic() + (self.timeout_s if timeout_s is None else timeout_s)
            buf = bytearray()
            while True:
                try:
                    chunk = port.read(1)  # blocks up to the port timeout (50 ms)
                except (serial.SerialException, OSError) as exc:
                    raise DeviceError(f"{self.name}: connection lost on {self.url} ({exc})") from None
                if chunk:
                    buf += chunk
                    if buf.endswith(terminator):
                        self._record("RX", bytes(buf))
                        return bytes(buf[: -len(terminator)])
                elif time.monotonic() > deadline:
                    if buf:
                        self._record("RX", bytes(buf))
                        raise DeviceError(f"{self.name}: incomplete reply {bytes(buf)!r} (no {terminator!r} "
                                          f"within {timeout_s or self.timeout_s} s)")
                    raise DeviceError(f"{self.name}: no reply within {timeout_s or self.timeout_s} s")

    def read_exact(self, n: int, timeout_s: float | None = None) -> bytes:
        """Read exactly `n` bytes (length-framed protocols); fewer within the timeout is an error."""
        with self._lock:
            port = self._need_port()
            deadline = time.monotonic() + (self.timeout_s if timeout_s is None else timeout_s)
            buf = bytearray()
            while len(buf) < n:
                try:
                    buf += port.read(n - len(buf))
                except (serial.SerialException, OSError) as exc:
                    raise DeviceError(f"{self.name}: connection lost on {self.url} ({exc})") from None
                if len(buf) < n and time.monotonic() > deadline:
                    if buf:
                        self._record("RX", bytes(buf))
                    raise DeviceError(f"{self.name}: {len(buf)} of {n} bytes within "
                                      f"{timeout_s or self.timeout_s} s ({bytes(buf)!r})")
            self._record("RX", bytes(buf))
            return bytes(buf)

    def read_available(self, wait_s: float = 0.0) -> bytes:
        """Whatever the device has sent (after waiting `wait_s`)."""
        with self._lock:
            port = self._need_port()
            if wait_s:
                time.sleep(wait_s)
            try:
                data = port.read(port.in_waiting or 0) if port.in_waiting else b""
            except (serial.SerialException, OSError) as exc:
                raise DeviceError(f"{self.name}: connection lost on {self.url} ({exc})") from None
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
