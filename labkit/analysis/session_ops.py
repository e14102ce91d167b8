"""Reading a session's calibration and opening what a command was pointed at.

    s, ids = session_for("run1.h5")          # or a bare export / image folder, wrapped in OUT/session.h5
    mm_per_px = scale_of(s)
    T = crosstalk_of(s)
    settings = recording_settings(s, "rec_00001")   # substrate_kind, line_row, liquid (stored per recording)

Per-recording analysis settings live in `/settings/<rec_id>` (attrs: substrate_kind, line_row,
liquid as JSON); a command given `--substrate-kind`, `--line-row` or a liquid stores them there,
so later commands on the session use them without being told again.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import yaml

from ..errors import CalibrationError, SessionError
from ..io import images, photron
from ..io.session import Session


def scale_of(session: Session, override: float | None = None, rec_id: str | None = None) -> float:
    """mm per pixel: the override, else the recording's own (an image folder's), else /calibration/scale,
    else the rig YAML's camera.mm_per_px."""
    if override:
        return float(override)
    if rec_id is not None:
        own = getattr(open_export(session, rec_id), "mm_per_px", None)
        if own:
            return float(own)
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


def calibrated_crosstalk(session: Session) -> np.ndarray | None:
    """The session's measured 3x3 crosstalk matrix, or None when it has none."""
    try:
        arrays, _ = session.read_group("calibration/crosstalk")
        return arrays["matrix"]
    except SessionError:
        return None


def crosstalk_of(session: Session) -> np.ndarray:
    """The session's 3x3 crosstalk matrix (/calibration/crosstalk), else the synthetic sensor's."""
    try:
        arrays, _ = session.read_group("calibration/crosstalk")
        return arrays["matrix"]
    except SessionError:
        from ..synth.optics import Sensor

        return np.asarray(Sensor().crosstalk)


def session_for(target: str | Path, out: str | Path | None = None, fps: float | None = None,
                mm_per_px: float | None = None) -> tuple[Session, list[str]]:
    """Open a session file, or wrap a bare export or image folder in a session OUT/session.h5.

    An image folder (numbered frames, no Photron header) needs its frame rate: `fps`, or the
    folder's sidecar from an earlier ingest; given, `fps`/`mm_per_px` are written to the sidecar.
    Returns (session, rec ids).
    """
    target = Path(target)
    if target.suffix.lower() in (".h5", ".hdf5"):
        s = Session(target)
        ids = [r["id"] for r in s.recordings()]
        if not ids:
            raise SessionError(f"{target}: no recordings registered; run 'labkit session ingest' first")
        return s, ids
    if images.is_image_folder(target):
        prepare_image_folder(target, fps, mm_per_px)
        out = Path(out or target.parent / "labkit_out")
        s = Session.create(out / "session.h5", exist_ok=True)
        rid, _ = s.add_recording(target)
        return s, [rid]
    photron.open(target)  # a clear error if it is not an export
    out = Path(out or target.parent / "labkit_out")
    s = Session.create(out / "session.h5", exist_ok=True)
    rid, _ = s.add_recording(photron.find_partner_files(target)[0])
    return s, [rid]


def prepare_image_folder(folder: Path, fps: float | None, mm_per_px: float | None):
    """Check an image folder opens; write its fps/mm_per_px sidecar when given. Returns the recording."""
    side = images.read_sidecar(folder)
    if fps is not None or (mm_per_px is not None and mm_per_px != side.get("mm_per_px")):
        fps = fps if fps is not None else side.get("fps")
        if fps is None:
            raise images.ImageFolderError(f"{folder}: an image folder needs its frame rate: give --fps")
        images.open(folder, fps, mm_per_px)  # refuse before writing anything
        images.write_sidecar(folder, fps, mm_per_px if mm_per_px is not None else side.get("mm_per_px"))
    return images.open(folder)


def open_export(session: Session, rec_id: str):
    """The recording of a registered export (a Photron export or an image folder)."""
    return photron.open(session.export_path(session.recording(rec_id)))


def recording_settings(session: Session, rec_id: str) -> dict:
    """Stored analysis settings of a recording: substrate_kind, line_row, liquid (dict); {} if none."""
    try:
        _, attrs = session.read_group(f"settings/{rec_id}")
    except SessionError:
        return {}
    out = {k: attrs[k] for k in ("substrate_kind", "line_row") if k in attrs and attrs[k] not in ("", None)}
    if attrs.get("liquid"):
        out["liquid"] = json.loads(attrs["liquid"]) if isinstance(attrs["liquid"], str) else attrs["liquid"]
    if "line_row" in out:
        out["line_row"] = float(out["line_row"])
        if not np.isfinite(out["line_row"]):
            del out["line_row"]
    return out


def store_settings(session: Session, rec_id: str, **changes) -> dict:
    """Merge `changes` (None values ignored) into the recording's stored settings; returns them."""
    changes = {k: v for k, v in changes.items() if v is not None}
    cur = recording_settings(session, rec_id)
    if not changes:
        return cur
    cur.update(changes)
    attrs = {"substrate_kind": cur.get("substrate_kind", ""), "line_row": float(cur.get("line_row", float("nan"))),
             "liquid": json.dumps(cur["liquid"]) if "liquid" in cur else ""}
    session.write_group(f"settings/{rec_id}", {}, attrs)
    return cur


def liquid_of(session: Session, rec_id: str, override=None):
    """The liquid of a recording: the override, else its stored setting, else the rig file's, else water."""
    from ..liquids import Liquid, from_config

    if override is not None:
        return override
    st = recording_settings(session, rec_id).get("liquid")
    if st:
        return Liquid(**st)
    rig = yaml.safe_load(session.info.get("rig_yaml") or "") or {}
    return from_config(rig.get("liquid"))
