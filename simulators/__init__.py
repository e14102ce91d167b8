"""Byte-level device simulators for labkit (GRBL 1.1h, New Era NE-1000, BNC 575-style pulse
generator), a simulated camera and the simulated rig that ties them together.

In-process, a simulator is reached through a pyserial URL once `register()` has run:

    sim://grbl                  a new GRBL simulator
    sim://grbl/dispenser1       a named instance (shared by every port that opens that name)
    sim://grbl?fault=stall,slow with faults (see simulators.base)

`replay://NAME` plays back a recorded (sent, answered) exchange installed with
`simulators.replay.install(NAME, pairs)` (real-firmware transcripts, manuals' examples).
`simulators.fault_matrix` runs the rig's fault matrix (tests and benchmarks/rig_faults.py).

As a separate process: `python -m simulators grbl --pty` (prints the pseudo-terminal path) or
`--tcp PORT` (then use `socket://localhost:PORT`). labkit itself never imports this package
except to build a rig whose file says `simulated: true` (labkit.hardware.rig.open_rig imports
`simulators.rig` then, and only then): `simulators.rig` registers, in labkit's registry of device
backends (labkit.hardware.backends), a simulated port for each backend it has a simulator for.
"""

from __future__ import annotations

import threading

import serial

_instances: dict[str, object] = {}
_lock = threading.Lock()
KINDS = ("grbl", "ne1000", "pulsegen")


def make(kind: str, faults=None, **kw):
    """A new simulator of `kind` ('grbl', 'ne1000' or 'pulsegen')."""
    if kind == "grbl":
        from .grbl import GrblSim

        return GrblSim(faults, **kw)
    if kind == "ne1000":
        from .ne1000 import NE1000Sim

        return NE1000Sim(faults, **kw)
    if kind == "pulsegen":
        from .pulsegen import PulseGenSim

        return PulseGenSim(faults, **kw)
    raise ValueError(f"unknown simulator kind {kind!r}; expected one of {KINDS}")


def instance(kind: str, name: str | None = None, faults=None, **kw):
    """The named simulator instance (created on first use); unnamed -> always a new one."""
    if name is None:
        return make(kind, faults, **kw)
    with _lock:
        key = f"{kind}/{name}"
        if key not in _instances:
            _instances[key] = make(kind, faults, **kw)
        return _instances[key]


def put(kind: str, name: str, sim) -> None:
    """Install a prepared simulator under a name (e.g. one wired into a simulated rig)."""
    with _lock:
        _instances[f"{kind}/{name}"] = sim


def forget(kind: str | None = None, name: str | None = None) -> None:
    with _lock:
        if kind is None:
            _instances.clear()
        else:
            _instances.pop(f"{kind}/{name}", None)


def register() -> None:
    """Let `serial.serial_for_url` open `sim://...` URLs."""
    if "simulators.urlhandler" not in serial.protocol_handler_packages:
        serial.protocol_handler_packages.append("simulators.urlhandler")


register()
