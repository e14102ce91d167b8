"""The camera and stage of a real rig, as far as labkit drives them: both by hand.

The high-speed camera is triggered by the rig itself (its frame sync drives the LEDs' pulse
generator) and downloads exports into a folder; `ExportFolderCamera.trigger` asks the operator
for a calibration clip. The substrate stage is set by the operator at each mount prompt;
`ManualStage` keeps what was confirmed so that each drop records it.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

from .devices import Reading, Status, data_key, reading


@dataclass
class ExportFolderCamera:
    export_folder: Path
    errors: list = field(default_factory=list)

    def connect(self):
        return self

    def close(self) -> None:
        pass

    def trigger(self, lights: dict[str, bool], operator: Callable[[str], None] | None = None) -> Status:
        on = ", ".join(k for k, v in lights.items() if v) or "no"
        return Status.run(lambda: operator and operator(f"Record a calibration clip with {on} light(s) on the card"))

    def settle(self, timeout_s: float = 10.0) -> None:
        pass  # the camera downloads on its own; capture.await_export waits for complete files

    def read(self) -> Reading:
        n = len(list(Path(self.export_folder).glob("*.cih*"))) if Path(self.export_folder).is_dir() else 0
        return reading(exports_in_folder=n)

    def data_keys(self) -> dict:
        return {"exports_in_folder": data_key("integer")}

    def describe(self) -> dict:
        return {"backend": "export folder", "export_folder": str(self.export_folder)}

    def probe(self) -> dict:
        """Whether the export folder exists and how many exports (.cih headers) it holds."""
        folder = Path(self.export_folder)
        return {"exists": folder.is_dir(), "exports_in_folder": self.read()["exports_in_folder"]["value"]}

    def stop(self) -> None:
        pass  # nothing labkit started can keep running

    def reconnect(self) -> None:
        pass  # no link: the folder is read afresh each time


@dataclass
class ManualStage:
    substrate: str = ""
    alpha_deg: float = float("nan")

    def connect(self):
        return self

    def close(self) -> None:
        pass

    def set(self, substrate: str, alpha_deg: float) -> Status:
        def apply():
            self.substrate, self.alpha_deg = substrate, float(alpha_deg)
        return Status.run(apply)

    def read(self) -> Reading:
        return reading(substrate=self.substrate, alpha_deg=self.alpha_deg)

    def data_keys(self) -> dict:
        return {"substrate": data_key("string"), "alpha_deg": data_key("number", "deg")}

    def describe(self) -> dict:
        return {"backend": "manual (operator mounts the substrate)"}

    def stop(self) -> None:
        pass  # the operator's stage does not move on its own

    def reconnect(self) -> None:
        pass  # no link
