"""Store a session's calibrations: the pixel scale and the 3x3 crosstalk matrix.

    /calibration/scale        attrs: mm_per_px, source (and recording, frame when measured)
    /calibration/crosstalk    arrays: matrix (3, 3), gains (3,); attrs: condition, sources, dark_counts
                              (mean count of the dark recording, 0 without one: what the matrix
                              was estimated against), source ("measured" or "synthetic sensor")
"""

from __future__ import annotations

import math

import numpy as np

from ..errors import LabkitError
from ..io.session import Session
from .session_ops import open_export


def calibrate_scale(session: Session, mm_per_px: float | None = None, cannula_od_mm: float | None = None,
                    recording: str | None = None, frame: int = 0, rows: tuple[int, int] = (0, 20),
                    source: str = "user") -> dict:
    """Store the pixel scale: given (`mm_per_px`), or measured from the cannula of outer diameter
    `cannula_od_mm` in image rows `rows` (A, B) of frame `frame` of `recording`. Returns the attrs stored."""
    if (mm_per_px is None) == (cannula_od_mm is None):
        raise LabkitError("give exactly one of --mm-per-px or --cannula-od-mm")
    if mm_per_px is not None:
        if not (isinstance(mm_per_px, (int, float)) and math.isfinite(mm_per_px) and mm_per_px > 0):
            raise LabkitError(f"--mm-per-px must be a positive finite number (mm per pixel), got {mm_per_px}")
        attrs = {"mm_per_px": mm_per_px, "source": source}
    else:
        from ..calib.scale import scale_from_cannula

        if not recording:
            raise LabkitError("--cannula-od-mm needs --recording (the clip that shows the cannula)")
        img = open_export(session, recording)[frame].astype(np.float64)
        gray = img.mean(-1) if img.ndim == 3 else img
        attrs = scale_from_cannula(gray, cannula_od_mm, slice(rows[0], rows[1]))
        attrs["recording"], attrs["frame"] = recording, frame
    session.write_group("calibration/scale", {}, attrs)
    return attrs


def calibrate_crosstalk(session: Session, red: str, green: str, blue: str, dark: str | None = None):
    """Estimate the crosstalk matrix from single-light recordings (ids) and store it. Returns the Crosstalk."""
    from ..calib.crosstalk import estimate_crosstalk

    def frames(rid):
        return open_export(session, rid)[:].astype(np.float64)

    dk = frames(dark).mean(0) if dark else 0.0
    ct = estimate_crosstalk({"red": frames(red), "green": frames(green), "blue": frames(blue)}, dark=dk)
    session.write_group("calibration/crosstalk", {"matrix": ct.matrix, "gains": ct.gains},
                        {"condition": ct.condition, "sources": {"red": red, "green": green, "blue": blue,
                                                                "dark": dark},
                         "dark_counts": float(np.mean(dk)), "source": "measured"})
    return ct


def store_synthetic_crosstalk(session: Session):
    """Store the synthetic sensor's crosstalk matrix and dark level as the session's calibration, on
    purpose (recorded as "synthetic sensor (assumed, not measured)"). Returns the Crosstalk."""
    from ..calib.crosstalk import Crosstalk
    from ..synth.optics import Sensor

    sensor = Sensor()
    m = np.asarray(sensor.crosstalk, float)
    ct = Crosstalk(m, np.ones(3), float(np.linalg.cond(m)), np.zeros(3, int))  # no gains: nothing was lit
    session.write_group("calibration/crosstalk", {"matrix": ct.matrix, "gains": ct.gains},
                        {"condition": ct.condition, "dark_counts": float(sensor.dark_counts),
                         "source": "synthetic sensor (assumed, not measured)"})
    return ct
