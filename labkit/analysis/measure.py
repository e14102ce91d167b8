"""Measure the drops of a session's recordings and store the results in the session.

    results = measure(session, ["rec_00001"])              # raises on the first bad recording
    results, failures = measure_each(session, ids)        # goes on; failures: {rec_id: message}

Stored per recording:

    /measurements/<rec_id>    attrs: V_GT_mm3, D0_mm, U0_m_s, contact frame, We/Re/Oh/Bo, substrate line,
                              mm_per_px and the calibration's provenance (mm_per_px_source,
                              crosstalk_source, dark_counts, dark_source), the substrate line with
                              its kind, the liquid, camera_levels (JSON); arrays: beta (n, 2): t_s,
                              beta; contact_angles_deg (n, 3)

Overrides (substrate kind, line row, liquid) are stored in /settings/<rec_id> first, so that
`reconstruct` later uses the same; without them the stored ones (or the rig file's liquid) apply.
"""

from __future__ import annotations

import numpy as np

from ..errors import LabkitError
from ..io.session import Session
from .session_ops import inputs_for, named, open_export


def measure_recording(session: Session, rec_id: str, mm_per_px: float | None = None, substrate_kind: str | None = None,
                      line_row: float | None = None, liquid=None, dark: float | None = None) -> dict:
    """Calibrate and measure one recording; store under /measurements/<rec_id>; return the values.

    `liquid`: a labkit.liquids.Liquid (default: the recording's stored one, the rig file's, water);
    `dark`: the camera's dark level in counts (default: calibrated, else from the data).
    """
    from ..recon.sequence import calibrate

    inp = inputs_for(session, rec_id, "measure", mm_per_px, dark, substrate_kind, line_row, liquid)
    st, liq, cal, dk, dk_src = inp.settings, inp.liquid, inp.calibration, inp.dark, inp.dark_source
    rec = open_export(session, rec_id)
    c = calibrate(rec, cal.mm_per_px, cal.crosstalk, dk, substrate_kind=st.get("substrate_kind", "auto"),
                  line_row=st.get("line_row"), liquid=liq)
    m = c.measurement
    d = m.to_dict()
    d["substrate_line"] = c.line.to_dict()
    d.update(cal.to_dict())
    d["dark_counts"] = float(sum(c.levels.dark) / 3) if hasattr(c.levels.dark, "__len__") else float(c.levels.dark)
    d["dark_source"] = dk_src if dk is not None else c.levels.source.get("dark", dk_src)
    d["camera_levels"] = c.levels.to_dict()  # stored as a json: attribute like every structured value
    arrays = {"beta": np.array(m.beta, float).reshape(-1, 2),
              "contact_angles_deg": np.array(m.contact_angles_deg, float).reshape(-1, 3)}
    attrs = {k: v for k, v in d.items() if k not in ("beta", "contact_angles_deg")}
    session.write_group(f"measurements/{rec_id}", arrays, attrs)
    return d


def measure(session: Session, rec_ids: list[str], mm_per_px: float | None = None, **settings) -> dict[str, dict]:
    """Measure each recording (see `measure_recording`, which takes `settings`); a LabkitError names
    the recording it came from."""
    out = {}
    for rid in rec_ids:
        try:
            out[rid] = measure_recording(session, rid, mm_per_px, **settings)
        except LabkitError as exc:
            raise named(exc, rid) from None
    return out


def measure_each(session: Session, rec_ids: list[str], mm_per_px: float | None = None,
                 **settings) -> tuple[dict[str, dict], dict[str, str]]:
    """Measure every recording that can be; returns (results, failures: {rec_id: one-line reason}).

    Only bad input (LabkitError) is caught and reported per recording; anything else is a bug and
    propagates."""
    results, failures = {}, {}
    for rid in rec_ids:
        try:
            results[rid] = measure_recording(session, rid, mm_per_px, **settings)
        except LabkitError as exc:
            failures[rid] = str(exc)
    return results, failures


def read_measurement(session: Session, rec_id: str) -> dict:
    """A recording's stored measurement: the attrs of /measurements/<rec_id> plus its arrays."""
    arrays, attrs = session.read_group(f"measurements/{rec_id}")
    return {**attrs, **arrays}
