"""Measure the drops of a session's recordings and store the results in the session.

    /measurements/<rec_id>    attrs: V_GT, D0, U0, contact frame, We/Re/Oh/Bo, substrate line, mm_per_px;
                              arrays: beta (n, 2): t_s, beta; contact_angles_deg (n, 3)
"""

from __future__ import annotations

import numpy as np

from ..io import photron
from ..io.session import Session
from .session_ops import crosstalk_of, scale_of


def measure(session: Session, rec_ids: list[str], mm_per_px: float | None = None) -> dict[str, dict]:
    """Calibrate and measure each recording; store under /measurements/<rec_id>. Returns {rec_id: dict}."""
    from ..recon.pipeline import calibrate_sequence
    from ..synth.optics import Sensor

    scale = scale_of(session, mm_per_px)
    ct = crosstalk_of(session)
    out = {}
    for rid in rec_ids:
        rec = photron.open(session.export_path(session.recording(rid)))
        line, m = calibrate_sequence(rec, scale, ct, Sensor().dark_counts)
        d = m.to_dict()
        d["substrate_line"] = line.to_dict()
        d["mm_per_px"] = scale
        arrays = {"beta": np.array(m.beta, float).reshape(-1, 2),
                  "contact_angles_deg": np.array(m.contact_angles_deg, float).reshape(-1, 3)}
        attrs = {k: v for k, v in d.items() if k not in ("beta", "contact_angles_deg")}
        session.write_group(f"measurements/{rid}", arrays, attrs)
        out[rid] = d
    return out
