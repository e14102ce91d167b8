"""The registry of device backends: which driver the rig file's `backend:` name builds, per role.

A role is a device of the rig that the rig file configures with a `backend:` name: "dispenser"
(a labkit.hardware.devices.Dispenser) and "leds" (a devices.Trigger whose `leds` dict names the
LEDs and whose `check(settings)` refuses widths beyond their limits). A backend is

    register_backend(role, name, factory)

where `factory(spec, url, log_path)` builds the driver, not yet connected, from the device's
rig-file section (`spec`: config.DispenserSpec or config.LedsSpec, validated), the port URL
(anything `serial.serial_for_url` opens; None only when the rig file gave none, which the rig
refuses before it connects) and the file its TX/RX log goes to (None: no log file). The rig file's
`backend:` is validated against this registry, so an unknown name is refused with the known ones.

Every driver implements its whole device protocol (devices.py): `connect()` (returns the driver),
`close()`, `read()` (named values with timestamps), `describe()` (a static dict of what it is and
how it is set up: no device I/O, so `rig check` reports it even for a device that does not answer),
`data_keys()` (optional: what `read()` returns, key by key, with no device I/O; labkit.bluesky
describes the device from it), `probe()` (optional: what the connected device reports now, for
`rig check`; default: its `read()` values), `stop()` (returns only once the device confirmed it stopped, else raises
errors.StopNotConfirmed, or errors.LinkLost when the port itself failed) and `reconnect()`
(reopen the port; the rig's safe stop calls it after a LinkLost and stops again).

The simulated rig (`simulated: true`) plugs in from outside through the same registry:
`register_simulated_port(role, name, provider)` with `provider(spec, simulation) -> url` starts
the simulator of that backend inside the simulation and returns the port URL the driver opens; the
driver itself is the production one. The simulation may also wire its own sensors into a driver it
built a port for (`simulation.wire(role, driver)`, e.g. a simulated light barrier).

Built-in backends register themselves at the end of their driver module (grbl.py, ne1000.py,
pulsegen.py); every module of this package is imported the first time the registry is asked, so
a new driver module needs no edit anywhere else.

A new pump is at most three files:

1. `labkit/hardware/<name>.py`: the driver (connect/close/read/describe/probe/stop/reconnect and
   the Dispenser methods prime/dispense/dispense_drop/check_rate/set), ending in
   `register_backend("dispenser", "<name>", factory)`; rig files then say `backend: <name>`.
2. `simulators/<name>.py`: its byte-level simulator (a simulators.base.DeviceSim) ending in
   `simulators.rig.register_simulator("dispenser", "<name>", start)`, where `start(spec, sim_rig)`
   returns (the `sim://` URL kind it answers on, the simulator with its `on_drop` wired to
   `sim_rig.drop_detached`); the simulated rig imports `simulators.<name>` when a rig file names
   it. The camera then records each drop the simulator lets fall while the LEDs are armed.
3. `tests/test_<name>.py`: the driver against its simulator, and a protocol on the simulated rig
   (tests/test_devices.py runs the NE-1000 this way).

A backend for a test or a lab's own device can also be registered from anywhere before the rig
file is loaded (`register_backend` at import of the caller's module; `unregister_backend` after).
"""

from __future__ import annotations

import importlib
import pkgutil
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

from ..errors import ConfigError

#: role -> what a driver of that role is, for error messages
ROLES = {"dispenser": "dispenser (syringe pump)", "leds": "LED trigger (pulse generator)"}
#: modules of this package that hold no backend (not imported by the discovery)
_INFRASTRUCTURE = {"backends", "devices", "errors", "rig", "serial_link"}

Factory = Callable[[Any, "str | None", "Path | None"], Any]
PortProvider = Callable[[Any, Any], str]


@dataclass(frozen=True)
class Backend:
    """One registered backend: the rig file's `backend:` name for a role, and its driver factory."""

    role: str
    name: str
    factory: Factory
    summary: str = ""


_backends: dict[str, dict[str, Backend]] = {}
_simulated: dict[tuple[str, str], PortProvider] = {}
_lock = threading.RLock()
_discovery = "no"  # "no", "running" (in the thread holding _lock), "done"


def _check_role(role: str) -> None:
    if role not in ROLES:
        raise ValueError(f"unknown device role {role!r}; roles: {', '.join(ROLES)}")


def register_backend(role: str, name: str, factory: Factory, summary: str = "", replace: bool = False) -> Backend:
    """Make `backend: name` in the rig file's `role` section build its driver with `factory`.

    Registering a name twice is an error unless `replace` (or the factory is the same one).
    """
    _check_role(role)
    if not name or not name.replace("-", "").replace("_", "").isalnum():
        raise ValueError(f"backend name {name!r} must be letters, digits, '-' or '_'")
    with _lock:
        old = _backends.setdefault(role, {}).get(name)
        if old is not None and not replace and old.factory is not factory:
            raise ValueError(f"{role} backend {name!r} is already registered ({old.factory.__module__})")
        b = Backend(role, name, factory, summary)
        _backends[role][name] = b
        return b


def unregister_backend(role: str, name: str) -> None:
    """Forget a backend (and its simulated port), e.g. one a test registered."""
    with _lock:
        _backends.get(role, {}).pop(name, None)
        _simulated.pop((role, name), None)


def register_simulated_port(role: str, name: str, provider: PortProvider) -> None:
    """Let the simulated rig build `role`'s `name` backend: `provider(spec, simulation)` starts its
    simulator and returns the port URL the (production) driver opens."""
    _check_role(role)
    with _lock:
        _simulated[(role, name)] = provider


def _discover() -> None:
    """Import every driver module of this package once: each registers its backends."""
    global _discovery
    if _discovery == "done":
        return
    with _lock:  # another thread waits here until the registry is complete
        if _discovery != "no":
            return  # done, or under way in this very thread (a driver module asked while imported)
        _discovery = "running"
        try:
            for mod in pkgutil.iter_modules([str(Path(__file__).resolve().parent)]):
                if not mod.name.startswith("_") and mod.name not in _INFRASTRUCTURE:
                    importlib.import_module(f"{__package__}.{mod.name}")
        finally:
            _discovery = "done"


def known(role: str) -> list[str]:
    """The backend names registered for `role`, sorted."""
    _check_role(role)
    _discover()
    with _lock:
        return sorted(_backends.get(role, {}))


def get(role: str, name: str) -> Backend:
    """The registered backend; ConfigError naming the known ones when there is none."""
    names = known(role)
    with _lock:
        b = _backends.get(role, {}).get(name)
    if b is None:
        raise ConfigError(f"unknown {role} backend {name!r}; known: {', '.join(names) or 'none'}")
    return b


def build(role: str, spec, url: str | None, log_path: Path | None = None):
    """The driver of the rig file's `role` section (`spec`, with its `backend`), on port `url`."""
    return get(role, spec.backend).factory(spec, url, log_path)


def simulated_port(role: str, spec, simulation) -> str:
    """The port URL of the simulator the simulated rig starts for `spec.backend`; ConfigError if
    no simulator was registered for it."""
    get(role, spec.backend)
    with _lock:
        provider = _simulated.get((role, spec.backend))
        have = sorted(n for r, n in _simulated if r == role)
    if provider is None:
        raise ConfigError(f"the simulated rig has no simulator for the {role} backend {spec.backend!r}; "
                          f"simulated {role} backends: {', '.join(have) or 'none'}")
    return provider(spec, simulation)


def simulated(role: str) -> list[str]:
    """The backend names of `role` the simulated rig can build, sorted."""
    with _lock:
        return sorted(n for r, n in _simulated if r == role)
