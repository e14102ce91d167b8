"""What a rig's devices are: the protocols every backend (real or simulated) implements.

A dispenser, a trigger (the LEDs' pulse generator), a camera and a stage each have
`connect()` (returns the device)/`close()`, `read()` -> {name: {"value": v, "timestamp":
time.time()}}, `describe()` -> a dict of static facts (no device I/O), `stop()`, which returns
only once the device confirmed it stopped and otherwise raises errors.StopNotConfirmed (or
errors.LinkLost when the port itself failed), and `reconnect()`, which reopens the device's link
after a LinkLost. A device may also have `data_keys()` -> what `read()` returns, key by key
({name: {"dtype", "shape", "units"}}, static: no device I/O; see `data_key`; every built-in
driver has one, labkit.bluesky's `describe()` is made from it), and `probe()` -> a dict of
what it reports now (`rig check`; without one its `read()` values are shown). Which driver a rig file's `backend:` builds is
registered in labkit.hardware.backends. Actions return a `Status` that can be waited on (`status.wait()` re-raises
the action's error), the shape ophyd/Bluesky expect. The runner and the demo use only these
methods, so a simulated rig (built by the `simulators` package out of the same protocols) and a
real one run the same code.
"""

from __future__ import annotations

import threading
import time
from typing import Any, Callable, Protocol, runtime_checkable

Reading = dict[str, dict[str, Any]]  # name -> {"value": ..., "timestamp": time.time()}


class Status:
    """The outcome of an action, done now or later; `wait()` blocks and re-raises its error."""

    def __init__(self):
        self._done = threading.Event()
        self.error: BaseException | None = None
        self.value: Any = None
        self._callbacks: list[Callable[["Status"], None]] = []

    @classmethod
    def run(cls, fn: Callable[[], Any], background: bool = False) -> "Status":
        """Run `fn` now (or in a thread) and return its status."""
        st = cls()

        def work():
            try:
                st.value = fn()
            except BaseException as exc:  # carried to whoever waits
                st.error = exc
            st._finish()
        if background:
            threading.Thread(target=work, daemon=True).start()
        else:
            work()
        return st

    def _finish(self) -> None:
        self._done.set()
        for cb in list(self._callbacks):
            cb(self)

    @property
    def done(self) -> bool:
        return self._done.is_set()

    @property
    def success(self) -> bool:
        return self.done and self.error is None

    def add_callback(self, cb: Callable[["Status"], None]) -> None:
        self._callbacks.append(cb)
        if self.done:
            cb(self)

    def wait(self, timeout: float | None = None) -> Any:
        if not self._done.wait(timeout):
            raise TimeoutError(f"action not finished within {timeout} s")
        if self.error is not None:
            raise self.error
        return self.value


def reading(**values) -> Reading:
    """A `read()` result with one timestamp for all values."""
    t = time.time()
    return {k: {"value": v, "timestamp": t} for k, v in values.items()}


def data_key(dtype: str, units: str | None = None) -> dict:
    """One entry of `data_keys()`: a scalar `read()` value of `dtype` ("number", "integer",
    "string" or "boolean", Bluesky's names) in `units` (None: none)."""
    if dtype not in ("number", "integer", "string", "boolean"):
        raise ValueError(f"data_key: dtype {dtype!r} is not one of number, integer, string, boolean")
    out = {"dtype": dtype, "shape": []}
    if units:
        out["units"] = units
    return out


@runtime_checkable
class Device(Protocol):
    def connect(self) -> Any: ...
    def close(self) -> None: ...
    def read(self) -> Reading: ...
    def describe(self) -> dict: ...
    def stop(self) -> None: ...
    def reconnect(self) -> None: ...


@runtime_checkable
class Homing(Protocol):
    """A dispenser with a homing cycle and an alarm lock (GRBL with `$22=1`): `labkit rig home|unlock`."""

    needs_homing: bool

    def home(self) -> Any: ...
    def unlock(self) -> Any: ...


@runtime_checkable
class Dispenser(Device, Protocol):
    """Pushes liquid: volumes in uL, rates in uL/s."""

    def prime(self, volume_ul: float, rate_ul_s: float) -> Any: ...
    def dispense(self, volume_ul: float, rate_ul_s: float) -> Any: ...
    def dispense_drop(self, step_ul: float, rate_ul_s: float, max_ul: float) -> float: ...
    def check_rate(self, rate_ul_s: float) -> None:
        """SafetyLimitError naming the range when the device cannot run `rate_ul_s` as given (too fast,
        or below the slowest rate it runs, which it would silently raise); touches no device."""
    def set(self, volume_ul: float, rate_ul_s: float | None = None) -> Status: ...


@runtime_checkable
class Trigger(Device, Protocol):
    """Lights the drop: per-LED widths/delays (s), armed to pulse on each frame."""

    def configure(self, settings: dict | None = None) -> dict: ...
    def arm(self) -> None: ...
    def disarm(self) -> None: ...
    def all_off(self) -> None: ...
    def trigger(self) -> Status: ...


@runtime_checkable
class Camera(Device, Protocol):
    """Records into an export folder; `trigger` asks for one recording (a calibration clip)."""

    export_folder: Any
    errors: list

    def trigger(self, lights: dict[str, bool], operator: Callable[[str], None] | None = None) -> Status: ...
    def settle(self, timeout_s: float = 10.0) -> None: ...


@runtime_checkable
class Stage(Device, Protocol):
    """Holds the substrate: which one, at which groove angle alpha (deg)."""

    def set(self, substrate: str, alpha_deg: float) -> Status: ...
