"""Simulated high-speed camera: renders an impact sequence into a real Photron export.

`record_impact()` renders frames at the protocol's frame rate, with pre-trigger frames (the
trigger is the moment of first contact, frame 0) in which the substrate is visible before the drop
enters, and writes `NAME.cihx` + `NAME.mraw` (12-bit mono or 36-bit colour) plus a ground-truth
sidecar `NAME.truth.json` (true volume per frame and the sequence parameters). Evaluation may read
the sidecar; reconstruction never does.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from ..fileutil import atomic_write_text
from ..io.photron_write import MrawWriter
from .impact import ImpactSequence
from .optics import Camera, RigOptics, Sensor
from .render import render
from .substrates import material_name_for

#: the camera name in every export labkit's simulated camera writes: how a recording is known to be
#: simulated (labkit.analysis.session_ops.is_simulated), so no other writer may use it
SIMULATED_CAMERA = "labkit simulated Nova R2"


@dataclass
class CameraSettings:
    """Frame geometry and timing of the simulated camera.

    The world origin (drop axis on the substrate) is at column `width/2` and at row
    `substrate_row`; `mm_per_px` is the object-side pixel size. `spp` and `aperture`: samples per
    pixel and camera model of the renders (labkit.synth.render.render). The default, one
    "overlap" ray at the pixel centre, keeps simulated recordings fast (about 0.2 s a frame);
    the training images' setting (labkit.synth.dataset: TRAIN_SPP 16 through the "traced"
    aperture) integrates over the pixel and the lens as a real camera does, at about 12x the time.
    """

    width: int = 320
    height: int = 256
    mm_per_px: float = 0.02
    substrate_row: float = 224.0
    fps: float = 7500.0
    shutter_s: float = 1 / 50000
    pre_trigger_frames: int = 50
    frames: int = 110
    color: bool = True
    bits: int = 12
    blur_mm_per_mm: float = 0.044
    spp: int = 1
    aperture: str = "overlap"

    def camera(self) -> Camera:
        return Camera(self.width, self.height, self.mm_per_px, -self.width / 2 * self.mm_per_px,
                      self.substrate_row * self.mm_per_px, blur_px_per_mm=self.blur_mm_per_mm / self.mm_per_px)


def _truth_path(stem: Path) -> Path:
    return stem.with_name(stem.name + ".truth.json")


def truth_path_for(header: str | Path) -> Path:
    """Where the ground-truth sidecar of an export would be."""
    return _truth_path(Path(header).with_suffix(""))


def record_impact(path: str | Path, seq: ImpactSequence, settings: CameraSettings | None = None,
                  lateral: bool = True, seed: int = 0, progress=None) -> Path:
    """Render `seq` into a Photron export at `path` (stem or .cihx); returns the header path."""
    st = settings or CameraSettings()
    stem = Path(path).with_suffix("") if Path(path).suffix.lower() in (".cihx", ".mraw") else Path(path)
    cam = st.camera()
    s = seq.substrate
    optics = RigOptics.paper(camera=cam, lateral=lateral, groove_pitch_mm=s.groove_pitch_mm,
                             groove_depth_mm=s.groove_depth_mm, alpha_deg=seq.alpha_deg,
                             sensor=Sensor(bits=st.bits), substrate_material=material_name_for(s.name))
    top_mm = st.substrate_row * st.mm_per_px
    truth = {"format": "labkit-truth", "format_version": 1, "sequence": {"D0_mm": seq.D0_mm, "U0_m_s": seq.U0_m_s, "case": s.name, "alpha_deg": seq.alpha_deg,
                          "liquid": asdict(seq.liquid), "oscillation": seq.oscillation, "phase": seq.phase},
             "camera": asdict(st), "frames": []}
    start = -st.pre_trigger_frames
    with MrawWriter(stem, st.width, st.height, bit_depth=36 if st.color else st.bits,
                    color="Color" if st.color else "Mono", fps=st.fps, shutter_s=st.shutter_s,
                    start_frame=start, trigger_frame=0, camera=SIMULATED_CAMERA) as w:
        for i in range(st.frames):
            t = (start + i) / st.fps
            shape = seq.shape_at(t)
            visible = float(shape.bounds()[0, 2]) < top_mm + 0.5
            if visible:
                ren = render(shape, optics, spp=st.spp, noise=True, seed=seed * 100003 + i, aperture=st.aperture)
                counts = ren.counts
            else:  # the drop is still above the view: render the empty scene
                from .shapes import Sphere

                far = Sphere(0.1, (0.0, 0.0, top_mm + 50.0))
                counts = render(far, optics, spp=1, noise=True, seed=seed * 100003 + i).counts
            frame = counts if st.color else counts[..., 2]
            w.append(frame)
            truth["frames"].append({"index": i, "t_s": t, "volume_mm3": shape.volume_mm3, "in_view": visible})
            if progress:
                progress(i + 1, st.frames)
    tp = _truth_path(stem)
    atomic_write_text(tp, json.dumps(truth, indent=1))
    return stem.with_suffix(".cihx")


def sequence_from_truth(truth: dict) -> ImpactSequence:
    """Rebuild the exact sequence from a sidecar (for evaluation against ground truth)."""
    from .impact import SUBSTRATES, Liquid

    q = truth["sequence"]
    return ImpactSequence(D0_mm=q["D0_mm"], U0_m_s=q["U0_m_s"], liquid=Liquid(**q["liquid"]),
                          substrate=SUBSTRATES[q["case"]], alpha_deg=q["alpha_deg"],
                          oscillation=q["oscillation"], phase=q["phase"])
