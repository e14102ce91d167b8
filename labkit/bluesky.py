"""labkit's devices as ophyd-style devices for Bluesky plans (optional extra `labkit[bluesky]`).

    from bluesky import RunEngine, plans as bp, plan_stubs as bps
    from labkit.bluesky import as_bluesky
    devs = as_bluesky(rig)                      # {"dispenser": ..., "leds": ..., "camera": ..., "stage": ...}
    RE = RunEngine({})
    RE(bp.count([devs["camera"]], num=3))       # each trigger records one export
    RE(bps.mv(devs["dispenser"], 2.0))          # set(2.0): dispense 2 uL

Each wrapper follows Bluesky's device protocol (name, read/describe with `<name>_<key>` keys,
read_configuration/describe_configuration, trigger/set returning `ophyd.status.Status`, stop)
on top of a labkit.hardware.devices object; the labkit device does the work, so limits, safe
stops and error messages are labkit's. `describe()` is the driver's static `data_keys()` (what
`read()` returns, with dtype and units) and the configuration is its static `describe()`
(backend, port, syringe, LED limits): neither sends anything to a device, so a RunEngine can
describe a device that does not answer. `stop()`, which the RunEngine calls on every device a
plan moved (`set`) when the plan ends, fails, or is paused or aborted, goes through the rig's
safe stop (motion stopped and LEDs off, confirmed), so a plan that dies leaves nothing moving or
lit. The RunEngine stops only devices a plan moved: one that was only triggered or read is not
stopped by it, but the safe stop of any moved device covers the whole rig.
"""

from __future__ import annotations

import threading
import time
from typing import Any

try:
    from ophyd.status import Status as _OphydStatus
except ImportError as exc:  # pragma: no cover - the extra is not installed
    raise ImportError("labkit.bluesky needs the optional extra: pip install 'labkit[bluesky]' "
                      f"(ophyd, bluesky) ({exc})") from None


def _dtype(v: Any) -> str:
    if isinstance(v, bool):
        return "boolean"
    if isinstance(v, (int, float)):
        return "number"
    if isinstance(v, str):
        return "string"
    return "array"


def _in_thread(fn, obj) -> _OphydStatus:
    st = _OphydStatus(obj=obj)

    def work():
        try:
            fn()
        except Exception as exc:  # the RunEngine re-raises it from the status
            st.set_exception(exc)
        else:
            st.set_finished()
    threading.Thread(target=work, daemon=True).start()
    return st


class BlueskyDevice:
    """A labkit device (labkit.hardware.devices protocol) in Bluesky's readable/movable shape."""

    def __init__(self, device, name: str, source: str = "labkit", rig=None):
        self.device, self.name, self.parent = device, name, None
        self._source = source
        self._rig = rig
        self.hints = {"fields": []}
        self.last_stop = None  # the rig's StopReport of the last stop()

    def _key(self, k: str) -> str:
        return f"{self.name}_{k}"

    def read(self) -> dict:
        return {self._key(k): dict(v) for k, v in self.device.read().items()}

    def describe(self) -> dict:
        """Bluesky's data keys of `read()`, from the driver's static `data_keys()` (no device I/O).
        A driver without `data_keys()` (one registered from outside labkit) is described from one
        `read()` instead, the only case that asks the device."""
        keys = getattr(self.device, "data_keys", None)
        if keys is None:
            spec = {}
            for k, v in self.device.read().items():
                val = v["value"]
                spec[k] = {"dtype": _dtype(val),
                           "shape": [len(val)] if _dtype(val) == "array" and hasattr(val, "__len__") else []}
        else:
            spec = keys()
        return {self._key(k): {"source": f"{self._source}:{self.name}.{k}", **dict(v)} for k, v in spec.items()}

    def _configuration(self) -> dict:
        """The driver's static description, flattened to scalars (`leds.red.channel` -> key)."""
        describe = getattr(self.device, "describe", None)
        flat: dict[str, Any] = {}

        def walk(prefix, v):
            if isinstance(v, dict):
                for k, w in v.items():
                    walk(f"{prefix}_{k}" if prefix else str(k), w)
            elif v is None or isinstance(v, (bool, int, float, str)):
                flat[prefix] = "" if v is None else v
        walk("", describe() if describe else {})
        return flat

    def read_configuration(self) -> dict:
        t = time.time()
        return {self._key(k): {"value": v, "timestamp": t} for k, v in self._configuration().items()}

    def describe_configuration(self) -> dict:
        return {self._key(k): {"source": f"{self._source}:{self.name}.describe.{k}", "dtype": _dtype(v), "shape": []}
                for k, v in self._configuration().items()}

    def stop(self, success: bool = False) -> None:
        """Stop the device; with the rig known (as_bluesky), through its safe stop: every device
        stopped, LEDs off, each confirmed (the report is kept in `last_stop`)."""
        if self._rig is not None:
            self.last_stop = self._rig.safe_stop()
        else:
            self.device.stop()


class BlueskyDispenser(BlueskyDevice):
    """`set(volume_ul)` dispenses that volume (at the rig's maximum flow, or `rate_ul_s`)."""

    def __init__(self, device, name: str = "dispenser", rate_ul_s: float | None = None, rig=None):
        super().__init__(device, name, rig=rig)
        self.rate_ul_s = rate_ul_s
        self.hints = {"fields": [self._key("dispensed_ul")]}

    def set(self, volume_ul: float) -> _OphydStatus:
        return _in_thread(lambda: self.device.set(float(volume_ul), self.rate_ul_s).wait(), self)


class BlueskyCamera(BlueskyDevice):
    """`trigger()` records one export and completes once the camera has written it."""

    def __init__(self, device, name: str = "camera", lights: dict | None = None, rig=None):
        super().__init__(device, name, rig=rig)
        self.lights = lights or {}

    def trigger(self) -> _OphydStatus:
        def record():
            self.device.trigger(self.lights).wait()
            self.device.settle(60.0)
            if self.device.errors:
                raise RuntimeError(f"camera failed: {self.device.errors[-1]}")
        return _in_thread(record, self)


class BlueskyStage(BlueskyDevice):
    """`set((substrate, alpha_deg))` records the mounted substrate."""

    def set(self, value) -> _OphydStatus:
        substrate, alpha = value
        return _in_thread(lambda: self.device.set(substrate, alpha).wait(), self)


def as_bluesky(rig) -> dict[str, BlueskyDevice]:
    """Bluesky devices for a connected labkit rig (labkit.hardware.rig.Rig); their `stop()` is
    the rig's safe stop."""
    return {"dispenser": BlueskyDispenser(rig.dispenser, rig=rig), "leds": BlueskyDevice(rig.leds, "leds", rig=rig),
            "camera": BlueskyCamera(rig.camera, rig=rig), "stage": BlueskyStage(rig.stage, "stage", rig=rig)}
