"""Replay of recorded byte exchanges through a real pyserial port (`replay://NAME`).

A script is a list of (sent, answered) byte pairs, e.g. from real-firmware transcripts or a
manual's examples. A driver opened on `replay://NAME` must write exactly the `sent` bytes in
order; each complete `sent` releases its `answered` bytes for reading. A write that departs
from the script raises `ReplayMismatch` (an AssertionError, so it is never mistaken for a
device fault); `Script.done` says whether every exchange happened. This is the shape of
PyMeasure's `expected_protocol`, on pyserial's own `serial_for_url`, so the driver's serial
layer (buffering, timeouts, framing) runs unchanged.
"""

from __future__ import annotations

import re
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

_scripts: dict[str, "Script"] = {}
_lock = threading.Lock()


class ReplayMismatch(AssertionError):
    """The host wrote bytes the recorded exchange does not have at this point."""


@dataclass
class Script:
    pairs: list[tuple[bytes, bytes]]
    greeting: bytes = b""  # sent by the device on open (e.g. a boot banner)
    position: int = 0
    sent_at: list[float] = field(default_factory=list)  # time.monotonic() of each complete `sent`

    @property
    def done(self) -> bool:
        return self.position == len(self.pairs)

    def remaining(self) -> list[tuple[bytes, bytes]]:
        return self.pairs[self.position:]


def install(name: str, pairs, greeting: bytes = b"") -> Script:
    """Register a script under `name` for `replay://name`; returns it (to check `done` later)."""
    script = Script([(bytes(a), bytes(b)) for a, b in pairs], bytes(greeting))
    with _lock:
        _scripts[name] = script
    return script


def get(name: str) -> Script:
    with _lock:
        if name not in _scripts:
            raise KeyError(f"no replay script named {name!r}")
        return _scripts[name]


def parse_transcript(path: str | Path) -> dict[str, list[tuple[bytes, bytes]]]:
    """Sessions of a transcript file in the tests/data format: '>> b"..."' then '<< b"..."'."""
    import ast

    sessions: dict[str, list] = {}
    current = None
    lines = Path(path).read_text().splitlines()
    for i, line in enumerate(lines):
        m = re.match(r"## session (\S+)", line)
        if m:
            current = sessions.setdefault(m.group(1), [])
            continue
        if line.startswith(">> ") and current is not None and i + 1 < len(lines) and lines[i + 1].startswith("<< "):
            current.append((ast.literal_eval(line[3:].strip()), ast.literal_eval(lines[i + 1][3:].strip())))
    return sessions


class Port:
    """The device side of a replay port (used by the pyserial handler)."""

    def __init__(self, script: Script):
        self.script = script
        self.tx = bytearray()
        self.rx = bytearray(script.greeting)

    def write(self, data: bytes) -> None:
        self.tx += data
        while self.tx:
            if self.script.done:
                raise ReplayMismatch(f"replay: host wrote {bytes(self.tx)!r} after the end of the recorded exchange")
            sent, answered = self.script.pairs[self.script.position]
            if self.tx[: len(sent)] == sent:
                del self.tx[: len(sent)]
                self.script.position += 1
                self.script.sent_at.append(time.monotonic())
                self.rx += answered
                continue
            if sent.startswith(bytes(self.tx)):
                return  # a partial write: wait for the rest
            raise ReplayMismatch(f"replay: exchange {self.script.position}: expected the host to send {sent!r}, "
                                 f"it sent {bytes(self.tx)!r}")

    def read(self, n: int) -> bytes:
        out = bytes(self.rx[:n])
        del self.rx[:n]
        return out
