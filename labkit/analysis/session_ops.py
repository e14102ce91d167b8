"""Reading a session's calibration and opening what a command was pointed at.

    s, ids = session_for("run1.h5")              # or a bare export, wrapped in OUT/session.h5
    cal = calibration_for(s, ids[0])             # scale, crosstalk, dark level, and where each came from
    cal.mm_per_px, cal.scale_source, cal.crosstalk, cal.dark_counts, cal.crosstalk_source

No silent fallbacks: a value that is not calibrated is either refused with the command that
fixes it, or (only where it is the truth) taken from the simulation and recorded as such.

- Pixel scale: the given override, else /calibration/scale, else the rig file's
  camera.mm_per_px as stored in the session (by `labkit run` only where the rig file sets it, or
  the rig is simulated: the simulated camera renders at that scale). Otherwise CalibrationError.
- Crosstalk matrix and dark level: /calibration/crosstalk; else, for a recording made by labkit's
  simulated camera (its header names exactly labkit.synth.camera.SIMULATED_CAMERA; decided per
  recording, not by the session's rig file), the synthetic sensor's, which is what rendered it; a mono recording needs no matrix and, without a
  dark calibration, is taken with a dark level of 0 counts (recorded so). Otherwise
  CalibrationError: real colour frames unmixed with the renderer's matrix would look plausible
  and be wrong, and nothing downstream could tell. `dark_level` turns a mono recording's
  uncalibrated 0 into "from the data" (labkit.recon.pipeline.camera_levels: its darkest region).
- A recording whose format carries a scale (an image folder's or TIFF stack's sidecar, a TIFF
  stack's ImageJ calibration; `Recording.mm_per_px`) has it used before /calibration/scale.
- Mono or colour is what the frames are as read (`Recording.is_colour`; a Photron "Raw" export
  without a CFA phase is mono frames, see labkit.io.photron), never the header's word alone.

Per-recording analysis settings live in `/settings/<rec_id>` (attrs: substrate_kind, line_row,
liquid, mm_per_px, dark_counts, each present only when given, with `<name>_source` saying which
command was given it); a command given `--substrate-kind`, `--line-row`, a liquid, `--mm-per-px`
or `--dark` stores them there, so later commands on the session use them without being told
again (`recording_settings`). A scale stored with the recording comes before the session's.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import yaml

from ..errors import CalibrationError, LabkitError, SessionError
from ..io import recording
from ..io.session import Session


@dataclass
class Calibration:
    """What a recording is measured and reconstructed with, and where each value came from."""

    mm_per_px: float
    scale_source: str
    crosstalk: np.ndarray  # (3, 3): column k = the camera's RGB response to light k
    dark_counts: float  # counts, subtracted before unmixing
    crosstalk_source: str

    def to_dict(self) -> dict:
        """The provenance as stored with each result (no arrays)."""
        return {"mm_per_px": self.mm_per_px, "mm_per_px_source": self.scale_source,
                "dark_counts": self.dark_counts, "crosstalk_source": self.crosstalk_source}


def _rig(session: Session) -> dict:
    """The rig file stored in the session (attribute rig_yaml) as a dict; {} when none was stored.
    SessionError naming the file when the stored text is not a YAML mapping."""
    text = session.info.get("rig_yaml") or ""
    try:
        rig = yaml.safe_load(text) or {}
    except yaml.YAMLError as exc:
        where = f" (line {exc.problem_mark.line + 1})" if getattr(exc, "problem_mark", None) else ""
        raise SessionError(f"{session.path}: the stored rig file (attribute rig_yaml of /) is not YAML{where}; "
                           f"the session file is damaged (check it with 'labkit session check {session.path}')"
                           ) from None
    if not isinstance(rig, dict):
        raise SessionError(f"{session.path}: the stored rig file (attribute rig_yaml of /) is a YAML "
                           f"{type(rig).__name__}, expected a mapping; the session file is damaged")
    return rig


def is_simulated(session: Session, rec_id: str) -> bool:
    """Whether a recording comes from labkit's simulated camera: its Photron header names exactly
    that camera (SIMULATED_CAMERA, written only by labkit.synth.camera and the simulated rig's
    camera; labkit's public writer names itself "labkit photron writer"). Decided per recording:
    a real export or image folder in a simulated rig's session is not simulated."""
    from ..synth.camera import SIMULATED_CAMERA

    camera = str(session.recording(rec_id).get("header", {}).get("camera", ""))
    return camera == SIMULATED_CAMERA


def scale_with_source(session: Session, override: float | None = None,
                      rec_id: str | None = None) -> tuple[float, str]:
    """(mm per pixel, where it came from): the override, else the recording's own (an image
    folder's sidecar), else /calibration/scale, else the rig file's camera.mm_per_px stored in the
    session. CalibrationError naming the fixes otherwise."""
    if override is not None:
        if not (np.isfinite(override) and override > 0):
            raise CalibrationError(f"--mm-per-px must be a positive finite number, got {override}")
        return float(override), "given (--mm-per-px)"
    if rec_id is not None:
        st = recording_settings(session, rec_id)
        if "mm_per_px" in st:
            return float(st["mm_per_px"]), st.get("mm_per_px_source", "stored with the recording")
        rec = open_export(session, rec_id)
        if rec.mm_per_px:
            return float(rec.mm_per_px), f"the recording's own ({rec.format}: {_own_scale_source(rec)})"
    try:
        _, attrs = session.read_group("calibration/scale")
        stored = attrs.get("mm_per_px")
        if isinstance(stored, bool) or not isinstance(stored, (int, float)):
            shown = "absent" if stored is None else repr(stored)[:40]
            raise CalibrationError(f"{session.path}: calibration/scale holds no number mm_per_px ({shown}); store "
                                   f"the scale again with 'labkit calibrate scale {session.path} --mm-per-px X'")
        stored = float(stored)
        if not (np.isfinite(stored) and stored > 0):
            raise CalibrationError(f"{session.path}: calibration/scale holds mm_per_px = {stored}; store a positive "
                                   f"finite scale with 'labkit calibrate scale {session.path} --mm-per-px X'")
        return stored, f"calibration/scale ({attrs.get('source', 'unknown')})"
    except SessionError:
        pass
    rig = _rig(session)
    v = (rig.get("camera") or {}).get("mm_per_px")
    if v:
        return float(v), "rig file camera.mm_per_px" + (" (simulated camera)" if rig.get("simulated") else "")
    raise CalibrationError(f"{session.path}: no pixel scale: run 'labkit calibrate scale {session.path} "
                           "--mm-per-px X' (or --cannula-od-mm D --recording ID), give --mm-per-px, "
                           "or set camera.mm_per_px in the rig file")


def scale_of(session: Session, override: float | None = None) -> float:
    """mm per pixel (see `scale_with_source`)."""
    return scale_with_source(session, override)[0]


def crosstalk_with_source(session: Session, rec_id: str) -> tuple[np.ndarray, float, str]:
    """(crosstalk (3, 3), dark level in counts, where they came from) for a recording (module docstring)."""
    try:
        arrays, attrs = session.read_group("calibration/crosstalk")
        dark = attrs.get("dark_counts", 0.0)
        if "matrix" not in arrays or isinstance(dark, bool) or not isinstance(dark, (int, float)):
            raise CalibrationError(f"{session.path}: calibration/crosstalk holds no matrix dataset or no number "
                                   f"dark_counts; calibrate again with 'labkit calibrate crosstalk {session.path} ...'")
        dark = float(dark)
        from ..calib.crosstalk import check_conditioning  # a bad stored matrix: a clear error, not LinAlgError

        check_conditioning(arrays["matrix"], f"{session.path}: calibration/crosstalk")
        return np.asarray(arrays["matrix"], float), dark, "calibration/crosstalk"
    except SessionError:
        pass
    from ..synth.optics import Sensor

    if is_simulated(session, rec_id):
        sensor = Sensor()
        return np.asarray(sensor.crosstalk, float), float(sensor.dark_counts), "synthetic sensor (simulated camera)"
    rec = session.recording(rec_id)
    color = rec.get("header", {}).get("color")
    if color is not None and color != "Color":  # frames are read as (H, W) (no CFA phase in a session)
        kind = "mono" if color == "Mono" else f"mono frames: a {color} export read without a CFA phase"
        return np.eye(3), 0.0, f"none needed ({kind}); dark level 0 counts (default, not calibrated)"
    raise CalibrationError(
        f"{session.path}: {rec_id} is a colour recording and the session has no crosstalk calibration: "
        f"record the red LED, green LED and blue backlight alone and run 'labkit calibrate crosstalk "
        f"{session.path} --red ID --green ID --blue ID [--dark ID]', or store the synthetic sensor's "
        f"matrix on purpose with 'labkit calibrate crosstalk {session.path} --synthetic'")


def crosstalk_of(session: Session, rec_id: str) -> np.ndarray:
    """The crosstalk matrix (3, 3) a recording is unmixed with (see `crosstalk_with_source`)."""
    return crosstalk_with_source(session, rec_id)[0]


def calibration_for(session: Session, rec_id: str, mm_per_px: float | None = None) -> Calibration:
    """Everything a recording is measured and reconstructed with, and its provenance."""
    scale, scale_src = scale_with_source(session, mm_per_px, rec_id)
    ct, dark, ct_src = crosstalk_with_source(session, rec_id)
    return Calibration(scale, scale_src, ct, dark, ct_src)


def named(exc: LabkitError, rec_id: str) -> LabkitError:
    """The same error (same class where it can be) with its message prefixed by the recording id."""
    if str(exc).startswith(f"{rec_id}: ") or f": {rec_id} " in str(exc):
        return exc
    try:
        return type(exc)(f"{rec_id}: {exc}")
    except TypeError:  # a subclass with a constructor of its own
        return LabkitError(f"{rec_id}: {exc}")


def session_for(target: str | Path, out: str | Path | None = None, fps: float | None = None,
                mm_per_px: float | None = None) -> tuple[Session, list[str]]:
    """Open a session file, or wrap a bare export or image folder in a session OUT/session.h5 (default
    OUT: the folder `labkit_out` beside the export).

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
    rec = prepare_recording(target, fps, mm_per_px)  # a clear error if labkit cannot read it
    out = Path(out or target.parent / "labkit_out")
    s = Session.create(out / "session.h5", exist_ok=True)
    rid, _ = s.add_recording(rec.header_path)
    return s, [rid]


def prepare_recording(path: Path, fps: float | None, mm_per_px: float | None):
    """Open a recording; for a format without its own frame rate or scale (an image folder, a
    TIFF stack), store the `fps`/`mm_per_px` given beside it first (its sidecar), refusing before
    anything is written. A format with its own (Photron) given either is refused by name."""
    reader = recording.reader_for(path)
    if (fps is not None or mm_per_px is not None) and reader.store_settings is not None:
        recording.store_settings(path, fps, mm_per_px)
    elif fps is not None:
        raise recording.RecordingError(f"{path}: {reader.description} carries its own frame rate; --fps is for "
                                       "image folders and TIFF stacks")
    return recording.open(path)


prepare_image_folder = prepare_recording  # the name earlier callers used


def _own_scale_source(rec) -> str:
    return "its sidecar" if any(str(p).endswith(".json") for p in rec.files) else "its calibration"


def open_export(session: Session, rec_id: str):
    """The recording registered as `rec_id`, opened by the reader of its format."""
    return recording.open(session.export_path(session.recording(rec_id)))


SETTINGS = ("substrate_kind", "line_row", "liquid", "mm_per_px", "dark_counts")


def recording_settings(session: Session, rec_id: str) -> dict:
    """Stored analysis settings of a recording: substrate_kind, line_row, liquid (dict), mm_per_px,
    dark_counts and their `<name>_source`, each only where stored; {} if none."""
    try:
        _, attrs = session.read_group(f"settings/{rec_id}")
    except SessionError:
        return {}
    out = {}
    for k in SETTINGS:
        v = attrs.get(k)
        if v is None or (isinstance(v, str) and v == ""):
            continue
        if k == "liquid":
            v = json.loads(v) if isinstance(v, str) else v
        elif k != "substrate_kind":
            v = float(v)
            if not np.isfinite(v):  # written by an older labkit for "not set"
                continue
        out[k] = v
        if f"{k}_source" in attrs:
            out[f"{k}_source"] = attrs[f"{k}_source"]
    return out


def store_settings(session: Session, rec_id: str, command: str = "", **changes) -> dict:
    """Merge `changes` (None values ignored) into the recording's stored settings; returns them.

    `command` (e.g. "reconstruct --mm-per-px") names where the values were given; it is stored as
    each changed setting's `<name>_source`.
    """
    changes = {k: v for k, v in changes.items() if v is not None}
    unknown = set(changes) - set(SETTINGS)
    if unknown:
        raise LabkitError(f"unknown recording settings: {', '.join(sorted(unknown))}")
    cur = recording_settings(session, rec_id)
    if not changes or all(cur.get(k) == v for k, v in changes.items()):
        return cur
    from ..io.session import now_iso

    for k, v in changes.items():
        cur[k] = v
        cur[f"{k}_source"] = f"given to labkit {command or 'directly'} ({now_iso()})"
    session.write_group(f"settings/{rec_id}", {}, cur)
    return cur


def liquid_of(session: Session, rec_id: str, override=None):
    """The liquid of a recording: the override, else its stored setting, else the rig file's, else water."""
    from ..liquids import Liquid, from_config

    if override is not None:
        return override
    st = recording_settings(session, rec_id).get("liquid")
    if st:
        return Liquid(**st)
    return from_config(_rig(session).get("liquid"))


def dark_level(cal: Calibration, override: float | None = None,
               stored: dict | None = None) -> tuple[float | None, str]:
    """(dark level in counts or None = from the data, where it comes from) for a recording:
    the override, else the recording's stored setting (`stored`: recording_settings), else the
    calibration's (a mono recording without dark calibration: from the data)."""
    if override is not None:
        return float(override), "given (--dark)"
    if stored and "dark_counts" in stored:
        return float(stored["dark_counts"]), stored.get("dark_counts_source", "stored with the recording")
    if cal.crosstalk_source.startswith("none needed"):  # mono, no dark calibration: the data's own
        return None, "from the data (darkest region; no dark calibration)"
    return cal.dark_counts, cal.crosstalk_source


@dataclass
class RecordingInputs:
    """What one recording is analysed with: calibration, stored settings, liquid, dark level."""

    calibration: Calibration
    settings: dict            # recording_settings after this command's changes
    liquid: object            # labkit.liquids.Liquid
    dark: float | None        # counts; None: from the data
    dark_source: str

    def options(self, resolution: int = 128, carve: bool = True, scale_free: bool = True,
                mesh_format: str = "ply"):
        """The ReconOptions of reconstructing this recording (its stored substrate kind, line row,
        liquid and dark level, with the command's grid and view rules)."""
        from ..recon.options import ReconOptions

        st = self.settings
        return ReconOptions(resolution=resolution, carve=carve, scale_free=scale_free,
                            substrate_kind=st.get("substrate_kind") or "auto", line_row=st.get("line_row"),
                            liquid=self.liquid, dark=self.dark, mesh_format=mesh_format)


def inputs_for(session: Session, rec_id: str, command: str, mm_per_px: float | None = None,
               dark: float | None = None, substrate_kind: str | None = None, line_row: float | None = None,
               liquid=None) -> RecordingInputs:
    """Store what the command was given for the recording (module docstring), then resolve everything
    the recording is analysed with. Bad values are refused before anything is stored."""
    for name, v in (("--mm-per-px", mm_per_px), ("--dark", dark), ("--line-row", line_row)):
        if v is not None and not np.isfinite(float(v)):
            raise CalibrationError(f"{name} must be a finite number, got {v}")
    if mm_per_px is not None and mm_per_px <= 0:
        raise CalibrationError(f"--mm-per-px must be positive (mm per pixel), got {mm_per_px}")
    st = store_settings(session, rec_id, command, substrate_kind=substrate_kind, line_row=line_row,
                        liquid=liquid.to_dict() if liquid is not None else None, mm_per_px=mm_per_px,
                        dark_counts=dark)
    cal = calibration_for(session, rec_id)
    dk, dk_src = dark_level(cal, None, st)
    return RecordingInputs(cal, st, liquid_of(session, rec_id, liquid), dk, dk_src)
