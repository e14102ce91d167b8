"""Measure the drops of a session's recordings and store the results in the session.

    /measurements/<rec_id>    attrs: V_GT, D0, U0, contact frame, We/Re/Oh/Bo, substrate line (with its
                              kind), liquid, camera levels, mm_per_px;
                              arrays: beta (n, 2): t_s, beta; contact_angles_deg (n, 3)

Overrides given here (substrate kind, line row, liquid) are stored in /settings/<rec_id> first, so
that `reconstruct` later uses the same.
"""

from __future__ import annotations

import json

import numpy as np

from ..io.session import Session
from .session_ops import (calibrated_crosstalk, crosstalk_of, liquid_of, open_export, recording_settings, scale_of,
                          store_settings)


def measure(session: Session, rec_ids: list[str], mm_per_px: float | None = None, substrate_kind: str | None = None,
            line_row: float | None = None, liquid=None, dark: float | None = None) -> dict[str, dict]:
    """Calibrate and measure each recording; store under /measurements/<rec_id>. Returns {rec_id: dict}.

    `liquid`: a labkit.liquids.Liquid (default: the recording's stored one, the rig file's, water);
    `dark`: the camera's dark level in counts (default: from the data).
    """
    from ..recon.pipeline import calibrate

    ct = crosstalk_of(session)
    out = {}
    for rid in rec_ids:
        st = store_settings(session, rid, substrate_kind=substrate_kind, line_row=line_row,
                            liquid=liquid.to_dict() if liquid is not None else None)
        liq = liquid_of(session, rid, liquid)
        scale = scale_of(session, mm_per_px, rid)
        rec = open_export(session, rid)
        cal = calibrate(rec, scale, ct, dark, substrate_kind=st.get("substrate_kind", "auto"),
                        line_row=st.get("line_row"), liquid=liq)
        m = cal.measurement
        d = m.to_dict()
        d["substrate_line"] = cal.line.to_dict()
        d["mm_per_px"] = scale
        d["camera_levels"] = cal.levels.to_dict()
        if not cal.levels.mono:
            d["camera_levels"]["source"]["crosstalk"] = (
                "the session's /calibration/crosstalk" if calibrated_crosstalk(session) is not None
                else "the training renders' matrix (no crosstalk calibration in the session)")
        arrays = {"beta": np.array(m.beta, float).reshape(-1, 2),
                  "contact_angles_deg": np.array(m.contact_angles_deg, float).reshape(-1, 3)}
        attrs = {k: v for k, v in d.items() if k not in ("beta", "contact_angles_deg")}
        attrs["camera_levels"] = json.dumps(attrs["camera_levels"])
        session.write_group(f"measurements/{rid}", arrays, attrs)
        out[rid] = d
    return out


__all__ = ["measure", "recording_settings"]
