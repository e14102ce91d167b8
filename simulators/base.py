"""Common machinery of the byte-level device simulators.

A simulator consumes the bytes a host writes (`feed`) and queues the bytes it answers, each with
the time it becomes readable (`read`), so slow replies can be simulated without threads. Its
physical state advances with the monotonic clock whenever the host talks to it.

Faults (`sim.faults`, a set; also from the URL query `?fault=a,b`):
    no_reply         answer nothing (a device with `obeys_when_silent`, the pulse generator,
                     still carries out what it hears: its reply line is dead; the others hang)
    garbage          answer random bytes instead of replies
    lost_terminator  drop the line terminator of replies
    disconnect       the link breaks (reads and writes raise) once a move starts
    alarm            the next move raises a hard-limit alarm
    stall            moves stop progressing (the motor stalls)
    slow             replies arrive `slow_s` seconds late
"""

from __future__ import annotations

import random
import threading
import time

from labkit.config import FAULTS  # noqa: F401 (labkit names the faults; each simulator implements them)


class LinkBroken(Exception):
    """Raised by a simulator whose link is broken (the port raises SerialException)."""


class DeviceSim:
    """Base class: output queue with ready times, fault flags, a lock, the clock."""

    terminator = b"\r\n"
    obeys_when_silent = False

    def __init__(self, faults: set[str] | None = None, slow_s: float = 0.5, seed: int = 0):
        unknown = set(faults or ()) - FAULTS
        if unknown:
            raise ValueError(f"unknown fault(s) {sorted(unknown)}; known: {sorted(FAULTS)}")
        self.faults = set(faults or ())
        self.slow_s = slow_s
        self.broken = False
        self._out: list[tuple[float, bytes]] = []
        self._lock = threading.RLock()
        self._rng = random.Random(seed)
        self.rx_log: list[bytes] = []
        self._mute = False

    # -- host side
    def feed(self, data: bytes) -> None:
        with self._lock:
            if self.broken:
                raise LinkBroken("link broken")
            self.rx_log.append(bytes(data))
            self.advance()
            if "no_reply" in self.faults:
                if self.obeys_when_silent:
                    self._mute = True
                    try:
                        self.handle(data)
                    finally:
                        self._mute = False
                return
            self.handle(data)

    def read(self, n: int) -> bytes:
        with self._lock:
            if self.broken:
                raise LinkBroken("link broken")
            self.advance()
            now = time.monotonic()
            out = bytearray()
            while self._out and self._out[0][0] <= now and len(out) < n:
                t, chunk = self._out[0]
                take = chunk[: n - len(out)]
                out += take
                if len(take) < len(chunk):
                    self._out[0] = (t, chunk[len(take):])
                else:
                    self._out.pop(0)
            return bytes(out)

    def in_waiting(self) -> int:
        with self._lock:
            self.advance()
            now = time.monotonic()
            return sum(len(c) for t, c in self._out if t <= now)

    # -- device side
    def reply(self, text: str | bytes, terminate: bool = True, delay: float = 0.0) -> None:
        if self._mute:
            return
        data = text.encode() if isinstance(text, str) else text
        if terminate:
            data += self.terminator
        if "garbage" in self.faults:
            data = bytes(self._rng.randrange(256) for _ in range(max(3, len(data))))
        if "lost_terminator" in self.faults and data.endswith(self.terminator):
            data = data[: -len(self.terminator)]
        delay += self.slow_s if "slow" in self.faults else 0.0
        # FIFO like a UART: nothing overtakes a reply that is still due
        ready = max(time.monotonic() + delay, self._out[-1][0] if self._out else 0.0)
        self._out.append((ready, data))

    def clear_output(self) -> None:
        self._out.clear()

    def handle(self, data: bytes) -> None:  # pragma: no cover - overridden
        raise TypeError(f"{type(self).__name__} does not handle input")

    def advance(self) -> None:
        """Advance physical state to now (overridden by devices that move)."""
