"""Simulated high-speed camera of the simulated rig: triggered by a falling drop, it writes a real
Photron export into the export folder (in a background thread, as a camera download would).

Modes:
- "render": the drop's impact rendered with labkit's ray tracer (labkit.synth.camera), D0 from
  the detached volume, U0 from the fall height, the substrate and alpha of the stage;
- "fast": a stand-in for long test campaigns: the silhouette of the falling and spreading drop
  drawn analytically (a valid export, no glare points), milliseconds per export.
If only lateral LEDs are on, the camera sees the white calibration card lit by them (used by the
crosstalk calibration step); with no light at all it records dark frames.
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from labkit.io.photron_write import MrawWriter
from labkit.synth.camera import SIMULATED_CAMERA, CameraSettings, record_impact
from labkit.synth.impact import SUBSTRATES, ImpactSequence
from labkit.synth.optics import Sensor
from labkit.synth.render import sensor_counts


@dataclass
class SimulatedCamera:
    folder: Path
    settings: CameraSettings = field(default_factory=CameraSettings)
    mode: str = "render"
    fall_height_mm: float = 25.0
    prefix: str = "drop"
    count: int = 0
    threads: list = field(default_factory=list)
    errors: list = field(default_factory=list)
    # injected faults (CAMERA_FAULTS): "no_reply" = the camera records nothing when triggered (not
    # armed, trigger cable off, download failed); "garbage" = it writes an export that is not one
    faults: set = field(default_factory=set)
    # flawed drops ("fast" mode): export number (1 = this camera's first) -> "satellite" (a small
    # second drop follows the drop) or "late_trigger" (the clip starts at contact)
    drop_faults: dict = field(default_factory=dict)

    def __post_init__(self):
        # a camera killed mid-download (kill -9 of the host) leaves its own partial files; it
        # discards them when it starts again, as it would restart an interrupted download
        if Path(self.folder).is_dir():
            for part in Path(self.folder).glob(f"{self.prefix}_*.part"):
                part.unlink(missing_ok=True)

    def next_name(self) -> Path:
        """The next free export name (a camera never overwrites an earlier recording)."""
        used = [int(p.stem.rsplit("_", 1)[1]) for p in self.folder.glob(f"{self.prefix}_*.*")
                if p.stem.rsplit("_", 1)[1].isdigit()]
        self.count = max([self.count, *used]) + 1
        return self.folder / f"{self.prefix}_{self.count:04d}"

    def trigger(self, volume_ul: float, substrate: str, alpha_deg: float, lights: dict[str, bool]) -> Path:
        """Record one export (asynchronously); returns its stem."""
        self.folder.mkdir(parents=True, exist_ok=True)
        stem = self.next_name()
        if "no_reply" in self.faults:
            return stem
        if "garbage" in self.faults:  # a header and data that no reader can make sense of
            rng = np.random.default_rng(self.count)
            stem.with_suffix(".cih").write_bytes(b"#Camera Information Header\n" + rng.bytes(300))
            stem.with_suffix(".mraw").write_bytes(rng.bytes(4096))
            return stem
        D0 = (6 * volume_ul / math.pi) ** (1 / 3)
        U0 = math.sqrt(2 * 9.81 * self.fall_height_mm * 1e-3)
        t = threading.Thread(target=self._record, args=(stem, D0, U0, substrate, alpha_deg, dict(lights)), daemon=True)
        t.start()
        self.threads.append(t)
        return stem

    def wait(self, timeout_s: float = 120.0) -> None:
        for t in self.threads:
            t.join(timeout_s)
        self.threads = [t for t in self.threads if t.is_alive()]

    def _record(self, stem, D0, U0, substrate, alpha, lights):
        try:
            if not lights.get("blue", False):
                self._card(stem, lights)
            elif self.mode == "render":
                seq = ImpactSequence(D0_mm=D0, U0_m_s=U0, substrate=SUBSTRATES.get(substrate, SUBSTRATES["SiOx"]),
                                     alpha_deg=alpha)
                record_impact(stem, seq, self.settings, lateral=lights.get("red", False) or lights.get("green", False),
                              seed=self.count)
            else:
                self._fast(stem, D0, U0, self.drop_faults.get(self.count, ""))
        except Exception as exc:  # reported by the rig; a camera thread must not die silently
            self.errors.append(f"{stem.name}: {exc}")

    def _writer(self, stem):
        st = self.settings
        return MrawWriter(stem, st.width, st.height, bit_depth=36 if st.color else st.bits,
                          color="Color" if st.color else "Mono", fps=st.fps, start_frame=-st.pre_trigger_frames,
                          trigger_frame=0, camera=SIMULATED_CAMERA)

    def _out(self, radiance):
        counts = sensor_counts(radiance, _Optics(), noise=True, seed=self.count)
        return counts if self.settings.color else counts[..., 2]

    def _card(self, stem, lights):
        st = self.settings
        with self._writer(stem) as w:
            for i in range(min(st.frames, 5)):
                rad = np.zeros((st.height, st.width, 3), np.float32)
                yy, xx = np.mgrid[0:st.height, 0:st.width]
                spot = np.exp(-(((xx - st.width / 2) / (st.width / 4)) ** 2 + ((yy - st.height / 2) / (st.height / 4)) ** 2))
                for k, name in enumerate(("red", "green")):
                    if lights.get(name):
                        rad[..., k] = 0.8 * spot
                w.append(self._out(rad))

    def _fast(self, stem, D0, U0, flaw=""):
        st = self.settings
        pre = 0 if flaw == "late_trigger" else st.pre_trigger_frames
        R_px = D0 / 2 / st.mm_per_px
        cx = st.width / 2
        with self._writer(stem) as w:
            yy, xx = np.mgrid[0:st.height, 0:st.width]
            for i in range(st.frames):
                t = (i - pre) / st.fps
                rad = np.zeros((st.height, st.width, 3), np.float32)
                rad[..., 2] = 0.85
                rad[int(st.substrate_row):, :, 2] = 0.0
                if t < 0:
                    gap = (-U0 * t - 4.905 * t * t) * 1e3 / st.mm_per_px
                    cy = st.substrate_row - R_px - gap
                    inside = (xx - cx) ** 2 + (yy - cy) ** 2 <= R_px ** 2
                    if flaw == "satellite":
                        inside |= (xx - cx) ** 2 + (yy - cy + 1.6 * R_px) ** 2 <= (R_px / 3) ** 2
                else:
                    beta = min(1.0 + 0.8 * math.sqrt(t / 2.4e-3), 1.8)
                    a = beta * R_px
                    b = (2 / 3) * R_px ** 3 / a ** 2 * 1.5  # half-spheroid of the drop's volume
                    inside = ((xx - cx) / a) ** 2 + ((yy - st.substrate_row) / b) ** 2 <= 1.0
                    inside &= yy < st.substrate_row
                rad[inside, 2] = 0.0
                w.append(self._out(rad))


class _Optics:
    sensor = Sensor()
