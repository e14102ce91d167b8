"""Measure the drops of a session's recordings and store the results in the session.

    results = measure(session, ["rec_00001"])              # raises on the first bad recording
    results, failures = measure_each(session, ids)        # goes on; failures: {rec_id: message}

Stored per recording:

    /measurements/<rec_id>    attrs: V_GT_mm3, D0_mm, U0_m_s, contact frame, We/Re/Oh/Bo, substrate line,
                              mm_per_px and the calibration's provenance (mm_per_px_source,
                              crosstalk_source, dark_counts); arrays: beta (n, 2): t_s, beta;
                              contact_angles_deg (n, 3)
"""

from __future__ import annotations

import numpy as np

from ..errors import LabkitError
from ..io import photron
from ..io.session import Session
from .session_ops import calibration_for, named


def measure_recording(session: Session, rec_id: str, mm_per_px: float | None = None) -> dict:
    """Calibrate and measure one recording; store under /measurements/<rec_id>; return the values."""
    from ..recon.pipeline import calibrate_sequence

    cal = calibration_for(session, rec_id, mm_per_px)
    rec = photron.open(session.export_path(session.recording(rec_id)))
    line, m = calibrate_sequence(rec, cal.mm_per_px, cal.crosstalk, cal.dark_counts)
    d = m.to_dict()
    d["substrate_line"] = line.to_dict()
    d.update(cal.to_dict())
    arrays = {"beta": np.array(m.beta, float).reshape(-1, 2),
              "contact_angles_deg": np.array(m.contact_angles_deg, float).reshape(-1, 3)}
    attrs = {k: v for k, v in d.items() if k not in ("beta", "contact_angles_deg")}
    session.write_group(f"measurements/{rec_id}", arrays, attrs)
    return d


def measure(session: Session, rec_ids: list[str], mm_per_px: float | None = None) -> dict[str, dict]:
    """Measure each recording (see `measure_recording`); a LabkitError names the recording it came from."""
    out = {}
    for rid in rec_ids:
        try:
            out[rid] = measure_recording(session, rid, mm_per_px)
        except LabkitError as exc:
            raise named(exc, rid) from None
    return out


def measure_each(session: Session, rec_ids: list[str],
                 mm_per_px: float | None = None) -> tuple[dict[str, dict], dict[str, str]]:
    """Measure every recording that can be; returns (results, failures: {rec_id: one-line reason}).

    Only bad input (LabkitError) is caught and reported per recording; anything else is a bug and
    propagates."""
    results, failures = {}, {}
    for rid in rec_ids:
        try:
            results[rid] = measure_recording(session, rid, mm_per_px)
        except LabkitError as exc:
            failures[rid] = str(exc)
    return results, failures


def read_measurement(session: Session, rec_id: str) -> dict:
    """A recording's stored measurement: the attrs of /measurements/<rec_id> plus its arrays."""
    arrays, attrs = session.read_group(f"measurements/{rec_id}")
    return {**attrs, **arrays}
