"""The simulated rig: a simulated dispenser + pulse generator + camera, wired like the real one.

Which simulator stands in for a device follows the rig file's `backend:` name. Each simulator is
registered here for its backend (`register_simulator(role, name, start)`); registering also
hands labkit.hardware.backends a simulated port provider, so `open_rig` builds the production
driver of any backend with a simulator, on the simulator's `sim://` port. Built in: the GRBL
and NE-1000 dispensers and the pulse generator; a rig file naming another backend makes the
rig import `simulators.<backend>`, which registers its own simulator when imported.

What a simulator plugged in here offers the rig: a dispenser simulator calls `on_drop(volume_ul)`
when a drop detaches (the rig passes `SimulatedRig.drop_detached`); a trigger simulator has
`running` and `led_on(channel)`. A simulator may also have `wire_driver(driver)`, called with
the driver built for it (the NE-1000's simulated light barrier is wired into the pump this way).

When the dispenser's simulated drop detaches while the pulse generator is armed, the camera is
triggered and writes an export with the lights that are on. The stage (substrate and alpha) is
set by the protocol runner when the operator confirms a mount prompt.
"""

from __future__ import annotations

import importlib
import itertools
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import simulators
from simulators.camera import SimulatedCamera
from simulators.grbl import Syringe
from simulators.ne1000 import NE1000Sim

from labkit.hardware import backends
from labkit.hardware.devices import Status, data_key, reading
from labkit.synth.camera import CameraSettings

_ids = itertools.count(1)

#: (role, backend name) -> start(spec, sim_rig) -> (pyserial URL kind, simulator)
Starter = Callable[[object, "SimulatedRig"], tuple]
_starters: dict[tuple[str, str], Starter] = {}


def register_simulator(role: str, name: str, start: Starter) -> None:
    """Let the simulated rig stand in for `role`'s `name` backend: `start(spec, sim_rig)` makes the
    simulator for the rig file's section `spec` and returns (URL kind, simulator); the rig installs
    it under its own name and gives the driver that `sim://KIND/NAME` port."""
    _starters[(role, name)] = start

    def provide(spec, simulation: "SimulatedRig") -> str:
        kind, sim = start(spec, simulation)
        return simulation.add(role, kind, sim)
    backends.register_simulated_port(role, name, provide)


@dataclass
class SimulatedRig:
    export_folder: Path
    camera_mode: str = "render"
    camera_settings: CameraSettings = field(default_factory=CameraSettings)
    fall_height_mm: float = 25.0
    faults: dict = field(default_factory=dict)
    substrate: str = "SiOx"
    alpha_deg: float = 0.0
    name: str = ""

    def __post_init__(self):
        self.name = self.name or f"rig{next(_ids)}"
        self.sims: dict[str, object] = {}  # role -> the simulator standing in for that device
        self.kinds: dict[str, str] = {}  # role -> its sim:// URL kind
        self.camera = SimulatedCamera(Path(self.export_folder), self.camera_settings, self.camera_mode,
                                      self.fall_height_mm)
        self.triggers = 0
        self.camera_device = SimulatedCameraDevice(self)
        self.stage_device = SimulatedStageDevice(self)

    def add(self, role: str, kind: str, sim) -> str:
        """Install `sim` as this rig's `role` device; returns the port URL that reaches it."""
        simulators.put(kind, f"{self.name}-{role}", sim)
        self.sims[role], self.kinds[role] = sim, kind
        return self.url(role)

    def url(self, role: str) -> str:
        return f"sim://{self.kinds[role]}/{self.name}-{role}"

    def faults_of(self, role: str) -> set:
        return set(self.faults.get(role, []))

    def wire(self, role: str, driver) -> None:
        """Called by open_rig with the driver built for `role`: the simulator may wire a sensor into it."""
        hook = getattr(self.sims.get(role), "wire_driver", None)
        if hook is not None:
            hook(driver)

    def _sim(self, role: str, kind: str):
        return self.sims.get(role) if self.kinds.get(role) == kind else None

    @property
    def dispenser_sim(self):
        return self.sims.get("dispenser")

    @property
    def leds_sim(self):
        return self.sims.get("leds")

    @property
    def grbl(self):
        """The GRBL simulator of the dispenser (None when the rig file's dispenser is another backend)."""
        return self._sim("dispenser", "grbl")

    @property
    def ne1000(self):
        """The NE-1000 simulator of the dispenser (None when the rig file's dispenser is another backend)."""
        return self._sim("dispenser", "ne1000")

    @property
    def pulsegen(self):
        """The pulse generator simulator of the LEDs (None for another LED backend)."""
        return self._sim("leds", "pulsegen")

    @property
    def dispenser_url(self) -> str:
        return self.url("dispenser")

    @property
    def leds_url(self) -> str:
        return self.url("leds")

    def stage(self, substrate: str, alpha_deg: float) -> None:
        self.substrate, self.alpha_deg = substrate, alpha_deg

    def lights(self, channels: dict[str, int]) -> dict[str, bool]:
        leds = self.leds_sim
        return {name: bool(leds and leds.led_on(ch)) for name, ch in channels.items()}

    channels = {"red": 1, "green": 2, "blue": 3}

    def drop_detached(self, volume_ul: float) -> None:
        """A dispenser simulator's drop fell: the camera records it if the LEDs are armed."""
        leds = self.leds_sim
        if leds is None or not leds.running:
            return  # LEDs not armed: the camera is not triggered (e.g. priming)
        self.triggers += 1
        self.camera.trigger(volume_ul, self.substrate, self.alpha_deg, self.lights(self.channels))

    _on_drop = drop_detached

    def record_lights(self, lights: dict[str, bool]) -> Path:
        """A calibration recording with the given lights (no drop): e.g. each LED alone."""
        return self.camera.trigger(4.7, self.substrate, self.alpha_deg, lights)

    def close(self) -> None:
        self.camera.wait()
        for role, kind in self.kinds.items():
            simulators.forget(kind, f"{self.name}-{role}")


class RigNE1000Sim(NE1000Sim):
    """The NE-1000 simulator on the simulated rig's cannula: what it infuses grows a pendant drop
    that detaches at Tate's law volume (the GRBL simulator's `Syringe` model, uL), calling
    `on_drop`, and latches a simulated light barrier that the pump driver reads as its detector."""

    def __init__(self, faults=None, syringe: Syringe | None = None, on_drop=None, **kw):
        super().__init__(faults, **kw)
        self.syringe = syringe or Syringe()
        self.on_drop = on_drop
        self.barrier = False  # a drop fell since the barrier was last read

    def advance(self) -> None:
        before = self.infused_ul
        super().advance()
        grown = self.infused_ul - before  # CLD INF clears the counter in a command, never in here
        if grown > 0:
            self._grow(grown)

    def _grow(self, ul: float) -> None:
        s = self.syringe
        s.pendant_ul += ul
        while s.pendant_ul >= s.detach_ul - 1e-9:
            s.pendant_ul = max(s.pendant_ul - s.detach_ul, 0.0)
            s.drops += 1
            s.drop_volumes_ul.append(s.detach_ul)
            self.barrier = True
            if self.on_drop:
                self.on_drop(s.detach_ul)

    def read_barrier(self) -> bool:
        """True once per detached drop (the latch is cleared by reading it)."""
        with self._lock:
            self.advance()
            fell, self.barrier = self.barrier, False
            return fell

    def wire_driver(self, driver) -> None:
        driver.detector = self.read_barrier


def _start_grbl(spec, rig: SimulatedRig):
    # the planner starts each move 5 ms after its ok (as the real firmware can): a `?` right after
    # `ok` may say Idle, so every run on the simulated rig exercises the early-Idle race
    sim = simulators.make("grbl", rig.faults_of("dispenser"), on_drop=rig.drop_detached, start_delay_s=0.005)
    # the simulated syringe is wired as the rig file says: -Z pushes the plunger if it says -Z
    sim.syringe.push_sign = spec.syringe.push_sign
    return "grbl", sim


def _start_ne1000(spec, rig: SimulatedRig):
    return "ne1000", RigNE1000Sim(rig.faults_of("dispenser"), on_drop=rig.drop_detached)


def _start_pulsegen(spec, rig: SimulatedRig):
    return "pulsegen", simulators.make("pulsegen", rig.faults_of("leds"))


register_simulator("dispenser", "grbl", _start_grbl)
register_simulator("dispenser", "ne1000", _start_ne1000)
register_simulator("leds", "pulsegen", _start_pulsegen)


class SimulatedCameraDevice:
    """The simulated camera as a labkit.hardware.devices.Camera."""

    def __init__(self, rig: SimulatedRig):
        self.rig = rig
        self.export_folder = Path(rig.export_folder)

    @property
    def errors(self) -> list:
        return self.rig.camera.errors

    def connect(self):
        return self

    def close(self) -> None:
        pass

    def trigger(self, lights, operator=None) -> Status:
        """A calibration clip with the lights the pulse generator has on (no operator needed)."""
        return Status.run(lambda: self.rig.record_lights(self.rig.lights(self.rig.channels)))

    def settle(self, timeout_s: float = 10.0) -> None:
        self.rig.camera.wait(timeout_s)

    def read(self):
        return reading(recordings=self.rig.camera.count, triggers=self.rig.triggers)

    def data_keys(self) -> dict:
        return {"recordings": data_key("integer"), "triggers": data_key("integer")}

    def describe(self) -> dict:
        st = self.rig.camera_settings
        return {"backend": "simulated camera", "mode": self.rig.camera_mode, "width": st.width, "height": st.height,
                "fps": st.fps, "frames": st.frames, "export_folder": str(self.export_folder)}

    def stop(self) -> None:
        """Returns once the recordings in progress are written (at most 10 s)."""
        self.rig.camera.wait(10.0)

    def reconnect(self) -> None:
        pass  # in-process: no link to reopen


class SimulatedStageDevice:
    """The simulated substrate stage as a labkit.hardware.devices.Stage."""

    def __init__(self, rig: SimulatedRig):
        self.rig = rig

    def connect(self):
        return self

    def close(self) -> None:
        pass

    def set(self, substrate: str, alpha_deg: float) -> Status:
        return Status.run(lambda: self.rig.stage(substrate, alpha_deg))

    def read(self):
        return reading(substrate=self.rig.substrate, alpha_deg=self.rig.alpha_deg)

    def data_keys(self) -> dict:
        return {"substrate": data_key("string"), "alpha_deg": data_key("number", "deg")}

    def describe(self) -> dict:
        return {"backend": "simulated stage"}

    def stop(self) -> None:
        pass

    def reconnect(self) -> None:
        pass


def build(config, folder: Path) -> SimulatedRig:
    """The simulated rig of a rig file (`simulated: true`): camera and stage; each device's
    simulator is started when open_rig asks the backends registry for its port."""
    simulators.register()
    for role, spec in config.device_sections().items():
        if spec.backend not in backends.simulated(role):
            try:  # a simulator of its own module registers itself when imported
                importlib.import_module(f"simulators.{spec.backend}")
            except ModuleNotFoundError as exc:
                if exc.name != f"simulators.{spec.backend}":
                    raise
    s, cam = config.simulation, config.camera
    st = CameraSettings(width=cam.width, height=cam.height, mm_per_px=cam.mm_per_px,
                        substrate_row=round(cam.height * 0.875), fps=cam.fps, frames=s.frames,
                        pre_trigger_frames=s.pre_trigger_frames, color=cam.color)
    sim = SimulatedRig(folder, s.camera_mode, st, s.fall_height_mm, s.faults)
    sim.channels = {n: c.channel for n, c in config.leds.channels.items()}
    return sim
