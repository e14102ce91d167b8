"""The rig as one object: dispenser, LED trigger, camera and stage (labkit.hardware.devices), from a rig file.

    rig = open_rig(load_rig("protocols/rig_simulated.yaml"))
    rig.connect(); ...; rig.safe_stop(); rig.close()

`open_rig` is the one place that knows about simulation: with `simulated: true` it imports the
`simulators` package (only then; labkit never imports it otherwise), which starts its simulated
devices and hands back the `sim://` ports and its camera and stage objects. The serial drivers
are the production ones either way, and the runner and demo see the same device protocols.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from ..config import RigConfig
from ..errors import LabkitError
from .grbl import GrblDispenser, SyringeConfig
from .manual import ExportFolderCamera, ManualStage
from .ne1000 import NE1000Pump
from .pulsegen import LedChannel, LedTrigger, PulseGenerator
from .serial_link import SerialLink


def _link_lost(exc: BaseException) -> bool:
    """Did the link itself fail (worth reopening), rather than the device's answers?"""
    text = str(exc)
    return "connection lost" in text or "write to" in text or "not open" in text or "cannot open" in text


def _one_line(exc: BaseException) -> str:
    return " ".join(str(exc).split()) or type(exc).__name__


@dataclass
class StopReport:
    """What a safe stop confirmed."""

    motion_stopped: bool = False
    leds_off: bool = False
    problems: list = field(default_factory=list)

    def summary(self) -> str:
        """'Motion stopped, LEDs off' when both are confirmed; otherwise says what is not."""
        motion = "Motion stopped" if self.motion_stopped else "Motion stop NOT confirmed"
        leds = "LEDs off" if self.leds_off else "LEDs NOT confirmed off"
        return f"{motion}, {leds}" + (f" ({'; '.join(self.problems)})" if self.problems else "")


@dataclass
class Rig:
    config: RigConfig
    dispenser: object
    leds: LedTrigger
    export_folder: Path
    simulation: object | None = None
    camera_frames: int | None = None  # frames per export when known (an export must have them)
    camera: object = None  # a devices.Camera (default: the export folder, triggered by hand)
    stage: object = None  # a devices.Stage (default: the operator mounts the substrate)
    connected: bool = False
    notes: list = field(default_factory=list)

    def __post_init__(self):
        self.camera = self.camera or ExportFolderCamera(self.export_folder)
        self.stage = self.stage or ManualStage()

    def devices(self) -> dict:
        return {"dispenser": self.dispenser, "leds": self.leds, "camera": self.camera, "stage": self.stage}

    def read(self) -> dict:
        """Every device's `read()` (a failing device gives its error instead of values)."""
        out = {}
        for name, dev in self.devices().items():
            try:
                out[name] = dev.read()
            except Exception as exc:
                out[name] = {"error": {"value": _one_line(exc), "timestamp": __import__("time").time()}}
        return out

    def connect(self) -> "Rig":
        self.dispenser.connect()
        self.leds.gen.connect()
        self.leds.all_off()
        self.connected = True
        return self

    def safe_stop(self) -> "StopReport":
        """Stop motion and switch the LEDs off, whatever state the devices are in.

        Each device gets a second try on a reopened link. The report says what was confirmed:
        a stop is only called done when the device answered that it stopped.
        """
        rep = StopReport()
        try:
            self.dispenser.abort()
            rep.motion_stopped = True
        except Exception as first:
            try:  # the link died (unplugged?): reopen it and stop again
                if not _link_lost(first):
                    raise first
                self.dispenser.link.reconnect(attempts=2, wait_s=0.1)
                self.dispenser.abort()
                rep.motion_stopped = True
                rep.problems.append(f"dispenser: first stop failed ({_one_line(first)}); stopped after reconnecting")
            except Exception as exc:  # keep going: the LEDs must still go off
                rep.problems.append(f"dispenser stop not confirmed: {_one_line(exc)}")
        try:
            self.leds.all_off()
            rep.leds_off = True
        except Exception as first:
            try:  # a second try on a fresh link
                if not _link_lost(first):
                    raise first
                self.leds.gen.link.reconnect(attempts=2, wait_s=0.1)
                self.leds.all_off()
                rep.leds_off = True
                rep.problems.append(f"LEDs: first switch-off failed ({_one_line(first)}); off after reconnecting")
            except Exception as exc:
                rep.problems.append(f"LEDs not confirmed off: {_one_line(exc)}")
        return rep

    def check(self) -> dict:
        """Connect to every device and report what was found."""
        out = {}
        d = self.dispenser
        if isinstance(d, GrblDispenser):
            st = d.status()
            state = st.state + (" (needs homing: $22=1)" if d.needs_homing else "")
            out["dispenser"] = {"backend": "grbl", "port": d.link.url, "firmware": d.firmware, "state": state,
                                "needs_homing": d.needs_homing,
                                "push_direction": "+Z" if d.push_sign > 0 else "-Z",
                                "z_mm": st.z_mm, "max_rate_mm_min": d.settings.get(112),
                                "max_travel_mm": d.settings.get(132), "steps_per_mm": d.settings.get(102),
                                "syringe_ul_per_mm": round(d.syringe.ul_per_mm, 4),
                                "max_flow_ul_s": round(d.syringe.max_flow_ul_s, 4)}
        else:
            out["dispenser"] = {"backend": "ne1000", "port": d.link.url, "firmware": d.version}
        g = self.leds.gen
        out["leds"] = {"port": g.link.url, "idn": g.idn, "running": g.query(":PULSE0:STAT") in ("1", "ON"),
                       "channels": {n: {"channel": c.channel, "width_us": float(g.query(f":PULSE{c.channel}:WIDT")) * 1e6,
                                        "limit_us": c.max_width_s * 1e6, "max_duty": c.max_duty}
                                    for n, c in self.leds.leds.items()}}
        out["camera"] = {"export_folder": str(self.export_folder), "exists": self.export_folder.is_dir(),
                         "mm_per_px": self.config.camera.mm_per_px}
        return out

    def close(self) -> None:
        for closer in (self.dispenser.close, self.leds.close, self.camera.close, self.stage.close):
            try:
                closer()
            except Exception:
                pass
        if self.simulation is not None:
            self.simulation.close()


def open_rig(config: RigConfig, log_dir: Path | None = None) -> Rig:
    """Build the drivers of a rig file (not yet connected)."""
    base = Path(config.base_dir)
    folder = Path(config.camera.export_folder)
    folder = folder if folder.is_absolute() else base / folder
    sim = None
    d_url, l_url = config.dispenser.port, config.leds.port
    camera = stage = None
    if config.simulated:
        try:
            import simulators.rig
        except ImportError as exc:  # pragma: no cover - the package ships with labkit
            raise LabkitError(f"simulated rig requested but the simulators package is missing ({exc})") from None
        if config.dispenser.backend != "grbl":
            raise LabkitError("the simulated rig drives a GRBL dispenser; set dispenser.backend: grbl")
        sim = simulators.rig.build(config, folder)
        d_url, l_url = sim.dispenser_url, sim.leds_url
        camera, stage = sim.camera_device, sim.stage_device
    log = (lambda n: (log_dir / f"{n}.log")) if log_dir else (lambda n: None)
    ds = config.dispenser
    if ds.backend == "grbl":
        sy = ds.syringe
        dispenser = GrblDispenser(SerialLink(d_url, "dispenser", ds.baudrate, ds.timeout_s, log_path=log("dispenser")),
                                  SyringeConfig(sy.inner_diameter_mm, sy.travel_mm, sy.max_flow_ul_s, sy.steps_per_mm,
                                                push_sign=sy.push_sign))
    else:
        dispenser = NE1000Pump(SerialLink(d_url, "pump", 9600, ds.timeout_s, log_path=log("pump")),
                               diameter_mm=ds.syringe.inner_diameter_mm, max_flow_ul_s=ds.syringe.max_flow_ul_s)
    ls = config.leds
    leds = LedTrigger(PulseGenerator(SerialLink(l_url, "pulse generator", ls.baudrate, ls.timeout_s,
                                                log_path=log("leds"))),
                      {n: LedChannel(c.channel, c.width_us * 1e-6, c.delay_us * 1e-6, c.max_width_us * 1e-6, c.max_duty)
                       for n, c in ls.channels.items()}, fps=ls.fps, master=ls.master)
    return Rig(config, dispenser, leds, folder, sim, camera_frames=config.simulation.frames if sim else config.camera.frames,
               camera=camera, stage=stage)

