"""List and remove the calibrations stored in a session (/calibration/<name>).

    list_calibrations(Session("s.h5"))        # [{"name": "crosstalk", "written_at": ..., ...}]
    remove_calibration(Session("s.h5"), "crosstalk")

Removing is one session transaction (the file is never half-changed); what was removed is
journaled, with its attributes, so the session keeps a trace of it.
"""

from __future__ import annotations

import json
from typing import Any

import h5py

from ..errors import SessionError
from ..io.session import Session, attrs_dict


def list_calibrations(session: Session) -> list[dict[str, Any]]:
    """One entry per stored calibration: name, its datasets with shapes, and its attributes."""
    out = []
    with session.read() as f:
        if "calibration" not in f:
            return out
        for name, g in f["calibration"].items():
            if not isinstance(g, h5py.Group):
                continue
            out.append({"name": name, "datasets": {k: list(v.shape) for k, v in g.items()
                                                   if isinstance(v, h5py.Dataset)}, **attrs_dict(g)})
    return out


def remove_calibration(session: Session, name: str) -> dict[str, Any]:
    """Delete /calibration/<name>; returns what it held (attributes). SessionError if absent."""
    names = [c["name"] for c in list_calibrations(session)]
    if name not in names:
        raise SessionError(f"{session.path}: no calibration named {name!r} (stored: {', '.join(names) or 'none'})")
    entry = next(c for c in list_calibrations(session) if c["name"] == name)
    with session.transaction() as f:
        del f["calibration"][name]
    session.journal_append({"event": "calibration_removed", "name": name,
                            "was": json.loads(json.dumps(entry, default=str))})
    return entry
