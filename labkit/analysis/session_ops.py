"""Reading a session's calibration and opening what a command was pointed at.

    s, ids = session_for("run1.h5")          # or a bare export, wrapped in OUT/session.h5
    mm_per_px = scale_of(s)
    T = crosstalk_of(s)
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import yaml

from ..errors import CalibrationError, SessionError
from ..io import photron
from ..io.session import Session


def scale_of(session: Session, override: float | None = None) -> float:
    """mm per pixel: the override, else /calibration/scale, else the rig YAML's camera.mm_per_px."""
    if override:
        return float(override)
    try:
        _, attrs = session.read_group("calibration/scale")
        return float(attrs["mm_per_px"])
    except SessionError:
        pass
    rig = yaml.safe_load(session.info.get("rig_yaml") or "") or {}
    v = (rig.get("camera") or {}).get("mm_per_px")
    if v:
        return float(v)
    raise CalibrationError(f"{session.path}: no pixel scale: give --mm-per-px, run 'labkit calibrate scale', "
                           "or set camera.mm_per_px in the rig file")


def crosstalk_of(session: Session) -> np.ndarray:
    """The session's 3x3 crosstalk matrix (/calibration/crosstalk), else the synthetic sensor's."""
    try:
        arrays, _ = session.read_group("calibration/crosstalk")
        return arrays["matrix"]
    except SessionError:
        from ..synth.optics import Sensor

        return np.asarray(Sensor().crosstalk)


def session_for(target: str | Path, out: str | Path | None = None) -> tuple[Session, list[str]]:
    """Open a session file, or wrap a bare export in a session OUT/session.h5. Returns (session, rec ids)."""
    target = Path(target)
    if target.suffix.lower() in (".h5", ".hdf5"):
        s = Session(target)
        ids = [r["id"] for r in s.recordings()]
        if not ids:
            raise SessionError(f"{target}: no recordings registered; run 'labkit session ingest' first")
        return s, ids
    photron.open(target)  # a clear error if it is not an export
    out = Path(out or target.parent / "labkit_out")
    s = Session.create(out / "session.h5", exist_ok=True)
    rid, _ = s.add_recording(photron.find_partner_files(target)[0])
    return s, [rid]
