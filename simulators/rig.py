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
        self.grbl = simulators.make("grbl", set(self.faults.get("dispenser", [])), on_drop=self._on_drop)
        self.pulsegen = simulators.make("pulsegen", set(self.faults.get("leds", [])))
        simulators.put("grbl", f"{self.name}-dispenser", self.grbl)
        simulators.put("pulsegen", f"{self.name}-leds", self.pulsegen)
        self.camera = SimulatedCamera(Path(self.export_folder), self.camera_settings, self.camera_mode,
                                      self.fall_height_mm)
        self.triggers = 0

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
