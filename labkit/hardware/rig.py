"""The rig as one object: dispenser, LED trigger, camera and stage (labkit.hardware.devices), from a rig file.

    rig = open_rig(load_rig("protocols/rig_simulated.yaml"))
    rig.connect(); ...; rig.safe_stop(); rig.close()

The dispenser and the LED trigger are built by the backend their rig-file section names
(labkit.hardware.backends); the rig itself knows no driver: connect, read, check, safe stop and
close loop over its devices and report per device.

`open_rig` is the one place that knows about simulation: with `simulated: true` it imports the
`simulators` package's rig module (only then; labkit never imports it otherwise), which
registers a simulated port for each backend it can stand in for and hands back its camera and
stage objects. The drivers are the production ones either way, and the runner and demo see the
same device protocols.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

from ..config import RigConfig
from ..errors import ConfigError, LabkitError
from . import backends
from .errors import LinkLost
from .manual import ExportFolderCamera, ManualStage

#: How a safe stop names each device's stop in its problems: (device, action, done, not done).
_STOP_WORDS = {"dispenser": ("dispenser", "stop", "stopped", "stop not confirmed"),
               "leds": ("LEDs", "switch-off", "off", "not confirmed off")}


def _link_failed(exc: BaseException | None) -> bool:
    """Did the link itself fail (worth reopening)? True when a LinkLost is the error or its cause."""
    seen = set()
    while exc is not None and id(exc) not in seen:
        if isinstance(exc, LinkLost):
            return True
        seen.add(id(exc))
        exc = exc.__cause__ if exc.__cause__ is not None or exc.__suppress_context__ else exc.__context__
    return False


def _one_line(exc: BaseException) -> str:
    return " ".join(str(exc).split()) or type(exc).__name__


@dataclass
class DeviceStop:
    """One device's part of a safe stop: confirmed or not, after a reconnect or not, and why not."""

    confirmed: bool = False
    reconnected: bool = False
    error: str = ""


@dataclass
class StopReport:
    """What a safe stop confirmed: per device (`devices`), and for the summary whether motion
    stopped (the dispenser) and the LEDs are off."""

    motion_stopped: bool = False
    leds_off: bool = False
    problems: list = field(default_factory=list)
    devices: dict = field(default_factory=dict)  # device name -> DeviceStop

    def summary(self) -> str:
        """'Motion stopped, LEDs off' when both are confirmed; otherwise says what is not."""
        motion = "Motion stopped" if self.motion_stopped else "Motion stop NOT confirmed"
        leds = "LEDs off" if self.leds_off else "LEDs NOT confirmed off"
        return f"{motion}, {leds}" + (f" ({'; '.join(self.problems)})" if self.problems else "")


def _probe(dev) -> dict:
    """What a connected device reports now: its `probe()`, else the values of its `read()`."""
    probe = getattr(dev, "probe", None)
    if probe is not None:
        return probe()
    return {k: v.get("value") if isinstance(v, dict) else v for k, v in dev.read().items()}


@dataclass
class Rig:
    config: RigConfig
    dispenser: object  # a devices.Dispenser, built by the rig file's dispenser backend
    leds: object  # a devices.Trigger, built by the rig file's leds backend
    export_folder: Path
    simulation: object | None = None
    camera_frames: int | None = None  # frames per export when known (an export must have them)
    camera: object = None  # a devices.Camera (default: the export folder, triggered by hand)
    stage: object = None  # a devices.Stage (default: the operator mounts the substrate)
    connected: bool = False
    notes: list = field(default_factory=list)
    connect_errors: dict = field(default_factory=dict)  # device name -> why its last connect failed

    def __post_init__(self):
        self.camera = self.camera or ExportFolderCamera(self.export_folder)
        self.stage = self.stage or ManualStage()

    def devices(self) -> dict:
        """Every device by name, in the order they are connected and stopped (motion first)."""
        return {"dispenser": self.dispenser, "leds": self.leds, "camera": self.camera, "stage": self.stage}

    def read(self) -> dict:
        """Every device's `read()` (a failing device gives its error instead of values)."""
        out = {}
        for name, dev in self.devices().items():
            try:
                out[name] = dev.read()
            except Exception as exc:
                out[name] = {"error": {"value": _one_line(exc), "timestamp": time.time()}}
        return out

    def _missing_ports(self) -> dict:
        """Device name -> the one-line error of a real rig's device whose rig-file section has no port."""
        out = {}
        for role in self.config.missing_ports():
            spec = self.config.device_sections()[role]
            out[role] = (f"{self.config.source}: no port for the {role} ({spec.backend}): set {role}.port to "
                         "its serial port (e.g. /dev/ttyUSB0 or COM3), or use the simulated rig "
                         "(simulated: true, or --simulate)")
        return out

    def connect(self, strict: bool = True) -> "Rig":
        """Connect every device in turn (each confirms what it is; the LEDs start off).

        strict (the default): a device that fails stops the connect with its error, and a real
        rig whose file lacks a port is refused with a ConfigError before any device is touched.
        Not strict (`rig check`): every device is tried and `connect_errors` says which failed.
        """
        self.connect_errors = dict(self._missing_ports())
        if strict and self.connect_errors:
            raise ConfigError("; ".join(self.connect_errors.values()))
        for name, dev in self.devices().items():
            if name in self.connect_errors:
                continue
            if strict:
                dev.connect()
                continue
            try:
                dev.connect()
            except Exception as exc:
                self.connect_errors[name] = _one_line(exc)
        self.connected = True
        return self

    def _stop_device(self, name: str, dev, rep: StopReport) -> bool:
        """Stop one device; a second try on a reopened link when the first failed on the link."""
        label, action, done, not_done = _STOP_WORDS.get(name, (name, "stop", "stopped", "stop not confirmed"))
        st = rep.devices[name] = DeviceStop()
        try:
            dev.stop()
            st.confirmed = True
        except Exception as first:
            try:
                if not _link_failed(first):
                    raise first
                dev.reconnect()  # the link died (unplugged?): reopen it and stop again
                st.reconnected = True
                dev.stop()
                st.confirmed = True
                rep.problems.append(f"{label}: first {action} failed ({_one_line(first)}); {done} after reconnecting")
            except Exception as exc:  # keep going: every other device must still stop
                st.error = _one_line(exc)
                rep.problems.append(f"{label} {not_done}: {st.error}")
        return st.confirmed

    def safe_stop(self) -> StopReport:
        """Stop every device (motion first, then the LEDs off, the camera, the stage), whatever
        state they are in.

        Each device whose stop failed on its link gets a second try on a reopened link. The report
        says what was confirmed per device: a stop is only called done when the device answered
        that it stopped.
        """
        rep = StopReport()
        for name, dev in self.devices().items():
            self._stop_device(name, dev, rep)
        rep.motion_stopped = rep.devices["dispenser"].confirmed
        rep.leds_off = rep.devices["leds"].confirmed
        return rep

    def check(self) -> dict:
        """Connect to every device (if not yet) and report each: device name -> its `describe()`,
        `ok`, and what it reports now (`probe()`) or, when it failed, `error`."""
        if not self.connected:
            self.connect(strict=False)
        out = {}
        for name, dev in self.devices().items():
            entry = {"ok": False}
            try:
                entry.update(dev.describe())
            except Exception as exc:  # a description needs no device; a bug in one is still reported
                entry["describe_error"] = _one_line(exc)
            err = self.connect_errors.get(name)
            if err is None:
                try:
                    entry.update(_probe(dev))
                except Exception as exc:
                    err = _one_line(exc)
            entry["ok"] = err is None
            if err is not None:
                entry["error"] = err
            out[name] = entry
        out["camera"].setdefault("mm_per_px", self.config.camera.mm_per_px)
        return out

    def close(self) -> None:
        for dev in self.devices().values():
            try:
                dev.close()
            except Exception:
                pass
        if self.simulation is not None:
            self.simulation.close()


def open_rig(config: RigConfig, log_dir: Path | None = None) -> Rig:
    """Build the drivers of a rig file (not yet connected): each device's registered backend, on
    its rig-file port or, with `simulated: true`, on the port of the simulator standing in for it."""
    base = Path(config.base_dir)
    folder = Path(config.camera.export_folder)
    folder = folder if folder.is_absolute() else base / folder
    sim = camera = stage = None
    if config.simulated:
        try:
            import simulators.rig
        except ImportError as exc:  # pragma: no cover - the package ships with labkit
            raise LabkitError(f"simulated rig requested but the simulators package is missing ({exc})") from None
        sim = simulators.rig.build(config, folder)
        camera, stage = sim.camera_device, sim.stage_device
    drivers = {}
    try:
        for role, spec in config.device_sections().items():
            url = backends.simulated_port(role, spec, sim) if sim is not None else spec.port
            drivers[role] = backends.build(role, spec, url, log_dir / f"{role}.log" if log_dir else None)
            if sim is not None:
                sim.wire(role, drivers[role])
    except BaseException:
        if sim is not None:
            sim.close()
        raise
    return Rig(config, drivers["dispenser"], drivers["leds"], folder, sim,
               camera_frames=config.simulation.frames if sim else config.camera.frames, camera=camera, stage=stage)
