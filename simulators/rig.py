"""The simulated rig: GRBL dispenser + pulse generator + camera, wired like the real one.

When the dispenser's simulated drop detaches while the pulse generator is armed, the camera is
triggered and writes an export with the lights that are on. The stage (substrate and alpha) is
set by the protocol runner when the operator confirms a mount prompt.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field
from pathlib import Path

import simulators
from simulators.camera import SimulatedCamera

from labkit.hardware.devices import Status, reading
from labkit.synth.camera import CameraSettings

_ids = itertools.count(1)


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
        # the planner starts each move 5 ms after its ok (as the real firmware can): a `?` right after
        # `ok` may say Idle, so every run on the simulated rig exercises the early-Idle race
        self.grbl = simulators.make("grbl", set(self.faults.get("dispenser", [])), on_drop=self._on_drop,
                                    start_delay_s=0.005)
        self.pulsegen = simulators.make("pulsegen", set(self.faults.get("leds", [])))
        simulators.put("grbl", f"{self.name}-dispenser", self.grbl)
        simulators.put("pulsegen", f"{self.name}-leds", self.pulsegen)
        self.camera = SimulatedCamera(Path(self.export_folder), self.camera_settings, self.camera_mode,
                                      self.fall_height_mm)
        self.triggers = 0
        self.camera_device = SimulatedCameraDevice(self)
        self.stage_device = SimulatedStageDevice(self)

    @property
    def dispenser_url(self) -> str:
        return f"sim://grbl/{self.name}-dispenser"

    @property
    def leds_url(self) -> str:
        return f"sim://pulsegen/{self.name}-leds"

    def stage(self, substrate: str, alpha_deg: float) -> None:
        self.substrate, self.alpha_deg = substrate, alpha_deg

    def lights(self, channels: dict[str, int]) -> dict[str, bool]:
        return {name: self.pulsegen.led_on(ch) for name, ch in channels.items()}

    channels = {"red": 1, "green": 2, "blue": 3}

    def _on_drop(self, volume_ul: float) -> None:
        if not self.pulsegen.running:
            return  # LEDs not armed: the camera is not triggered (e.g. priming)
        self.triggers += 1
        self.camera.trigger(volume_ul, self.substrate, self.alpha_deg, self.lights(self.channels))

    def record_lights(self, lights: dict[str, bool]) -> Path:
        """A calibration recording with the given lights (no drop): e.g. each LED alone."""
        return self.camera.trigger(4.7, self.substrate, self.alpha_deg, lights)

    def close(self) -> None:
        self.camera.wait()
        simulators.forget("grbl", f"{self.name}-dispenser")
        simulators.forget("pulsegen", f"{self.name}-leds")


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

    def describe(self) -> dict:
        st = self.rig.camera_settings
        return {"backend": "simulated camera", "mode": self.rig.camera_mode, "width": st.width, "height": st.height,
                "fps": st.fps, "frames": st.frames, "export_folder": str(self.export_folder)}

    def stop(self) -> None:
        self.rig.camera.wait(10.0)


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

    def describe(self) -> dict:
        return {"backend": "simulated stage"}

    def stop(self) -> None:
        pass


def build(config, folder: Path) -> SimulatedRig:
    """The simulated rig of a rig file (`simulated: true`), its ports ready to open."""
    simulators.register()
    s, cam = config.simulation, config.camera
    st = CameraSettings(width=cam.width, height=cam.height, mm_per_px=cam.mm_per_px,
                        substrate_row=round(cam.height * 0.875), fps=cam.fps, frames=s.frames,
                        pre_trigger_frames=s.pre_trigger_frames, color=cam.color)
    sim = SimulatedRig(folder, s.camera_mode, st, s.fall_height_mm, s.faults)
    sim.channels = {n: c.channel for n, c in config.leds.channels.items()}
    # the simulated syringe is wired as the rig file says: -Z pushes the plunger if it says -Z
    sim.grbl.syringe.push_sign = config.dispenser.syringe.push_sign
    return sim
