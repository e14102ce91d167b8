"""The HDF5 session store: one file per capture session, readable on its own in HDFView or h5web.

Layout (format_version 3; documented in README.md, "The session file"):

    /                       attrs: format_version, labkit_version, name, created (ISO 8601 with
                            offset), rig_yaml, provenance (JSON: command line, versions of labkit,
                            numpy, torch, h5py, python), about (one line saying what the file is)
    /recordings/rec_00001   one group per registered export; attrs hold the metadata (JSON for
                            nested values), the export's paths relative to the session file, sizes
                            and SHA-256 checksums and the header summary; frames stay in the
                            export unless copied, then /recordings/rec_00001/frames is an external
                            link to NAME.frames/rec_00001.h5
    /journal                (n,) JSON strings: protocol runner events, append-only
    /pending                (n,) JSON strings: metadata of protocol steps waiting for an export
    /calibration/<name>     datasets + attrs (provenance: time, command line, versions)
    /measurements/<rec_id>  per-recording measurement datasets + attrs
    /reconstruction/<rec_id>/<run>  one row per frame (resizable datasets of equal length): frame,
                            t_s, ok (bool), reason (why a frame was flagged, '' when ok), ...
    /reconstruction/<rec_id>/<run>_contours  the frames' sections (in-plane, out-of-plane, the
                            footprint, contact angle per azimuth) as contiguous ragged arrays: per
                            entry `frame` and `mesh` (path relative to the session file), per
                            section `<name>` (k, ...) the points of every entry and `<name>_index`
                            (entries, 2) the [start, stop) rows of each. One append per section per
                            commit whatever the frames in it (format 2 kept a group of datasets
                            and text attributes per frame: `<run>_contours/frame_NNNNN`, attrs
                            mesh, reason; read as before, and a run begun so keeps that layout)

Every dataset carries `units` (a string; for 2-D tables one string per column) and a
`description`; 2-D tables carry `columns` (one name per column). A dimensionless quantity has
units "1"; text datasets have units "".

Crash safety: every change is a transaction (labkit.io.store): HDF5 writes go to pages in memory,
a commit journals them (fsynced, with a commit marker), then writes them in place; a writer
killed before the marker changes nothing, one killed after has its commit replayed by the next
open. A commit costs what it changes, not the file's size. Readers see whole commits (a shared
lock the writer takes exclusively only while it writes pages). One reconstructed frame (its row,
its contours and its mesh reference) is one transaction (`store_frame`), so a frame is either
wholly stored or not at all; `frame_status`/`repair_run` find and drop the partial frames that
format_version 1 files could hold (row without contours), so that a resume redoes them. A lock
file keeps two writers from interleaving and names the one that holds it.

format_version 1 files (absolute `header_path_abs`, `ok` as int, no units) are read as before.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import json
import os
import shlex
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator

import h5py
import numpy as np

from .. import __version__
from .. import jsonutil
from ..errors import SessionError
from ..fileutil import atomic_path, file_sha256
from ..quantities import FRAME_QUANTITIES
from . import store

FORMAT_VERSION = 3
READABLE_VERSIONS = (1, 2, 3)
_STR = h5py.string_dtype()

ABOUT = ("labkit session file: Photron recordings of droplet impacts, their calibration, measurements "
         "and per-frame 3D reconstructions; every dataset has 'units' and 'description' attributes")

# units and meaning of the datasets labkit writes; names not listed fall back to their suffix
# (volume_mm3 -> mm^3, t_s -> s, ...). For 2-D tables: (columns, units per column).
_KNOWN: dict[str, tuple[str | list[str], str]] = {
    "frame": ("1", "frame index in the export (0 = first stored frame)"),
    "t_s": ("s", "time of the frame relative to the contact/trigger frame"),
    "ok": ("1", "True: reconstructed; False: flagged, see 'reason'"),
    "reason": ("", "why the frame was flagged ('' when ok)"),
    "volume_mm3": ("mm^3", "volume of the reconstructed surface (1 mm^3 = 1 uL)"),
    "area_mm2": ("mm^2", "area of the reconstructed surface"),
    "iou": ("1", "3D intersection over union with the simulated ground truth (NaN: no truth)"),
    "true_volume_mm3": ("mm^3", "volume of the simulated ground truth (NaN: no truth)"),
    "queries": ("1", "network queries spent on the frame"),
    "seconds": ("s", "wall time spent on the frame"),
    "checks": ("1", "failed checks against the camera, bits of labkit.recon.pipeline.CHECK_BITS "
                    "(1 reprojection, 2 depth, 4 volume; 0 = agrees)"),
    "reproj_iou": ("1", "IoU of the reconstruction's silhouette with the camera's"),
    "depth_ratio": ("1", "depth extent of the reconstruction over its in-plane width"),
    "volume_ratio": ("1", "reconstructed volume over V_GT"),
    "matrix": ("1", "crosstalk matrix: camera channel i = sum_j M[i, j] * light j"),
    "gains": ("1", "per-light gain of the crosstalk calibration"),
    "frames": ("DN", "camera frames, digital numbers (counts)"),
    "journal": ("", "protocol runner events, one JSON object per entry"),
    "pending": ("", "metadata of protocol steps waiting for an export, one JSON object per entry"),
    **FRAME_QUANTITIES,  # the reconstructed surface's footprint, spreading, apex, contact angles, flags
}
_TABLES: dict[str, tuple[list[str], list[str], str]] = {
    "beta": (["frame", "beta"], ["1", "1"], "spreading ratio beta = wetted diameter / D0 per frame after contact"),
    "contact_angles_deg": (["frame", "left_deg", "right_deg"], ["1", "deg", "deg"],
                           "apparent contact angles at the left and right contact points per frame"),
    "in_plane_xz": (["x_mm", "z_mm"], ["mm", "mm"],
                    "in-plane (x-z, image plane) section: segment end points, rows 2k and 2k+1 form segment k"),
    "out_of_plane_yz": (["y_mm", "z_mm"], ["mm", "mm"],
                        "out-of-plane (y-z, along the camera axis) section: rows 2k and 2k+1 form segment k"),
    "footprint_xy": (["x_mm", "y_mm"], ["mm", "mm"],
                     "wetted footprint (section just above the surface's base): rows 2k and 2k+1 form segment k"),
    "contact_angle_azimuth": (["azimuth_deg", "theta_deg"], ["deg", "deg"],
                              "contact angle per azimuth bin about the footprint's centroid (from +x towards +y)"),
}
_SUFFIX_UNITS = (("_mm3", "mm^3"), ("_mm2", "mm^2"), ("_mm", "mm"), ("_ul", "uL"), ("_um", "um"), ("_m_s", "m/s"),
                 ("_deg", "deg"), ("_px", "px"), ("_hz", "Hz"), ("_s", "s"))


def units_for(name: str, ndim: int = 1, ncols: int | None = None) -> dict[str, Any]:
    """The `units`, `description` (and for known 2-D tables `columns`) attributes of a dataset `name`."""
    if name in _TABLES and ndim == 2 and ncols == len(_TABLES[name][0]):
        cols, units, desc = _TABLES[name]
        return {"columns": np.array(cols, dtype=object), "units": np.array(units, dtype=object), "description": desc}
    if name in _KNOWN:
        u, desc = _KNOWN[name]
        return {"units": u, "description": desc}
    low = name.lower()
    for suffix, u in _SUFFIX_UNITS:
        if low.endswith(suffix):
            return {"units": u, "description": name}
    return {"units": "unspecified", "description": name}


def _label(ds: h5py.Dataset, units: dict[str, Any] | None = None) -> None:
    """Set units/description/columns on a dataset (explicit `units` entries win)."""
    name = ds.name.rsplit("/", 1)[-1]
    attrs = units_for(name, ds.ndim, ds.shape[1] if ds.ndim == 2 else None)
    if units:
        attrs.update(units)
    for k, v in attrs.items():
        if isinstance(v, np.ndarray):
            ds.attrs.create(k, v, dtype=_STR)
        else:
            ds.attrs[k] = v


# text as h5py stores it (variable-length UTF-8), for HDF5's own calls: the type in the file, and
# the one that converts from Python str objects in memory
_VSTR_FILE = h5py.h5t.py_create(_STR, logical=True)
_VSTR_MEM = h5py.h5t.py_create(_STR)
_F64 = h5py.h5t.py_create(np.dtype(float))


def _new_attr(oid: h5py.h5o.ObjectID, name: str, value: Any) -> None:
    """Attribute `name` = `value` on an object `oid` that does not have it, by HDF5's own calls.

    Stored as h5py's `attrs[name] = value` stores it (text as variable-length UTF-8, scalar or
    1-D), at about 0.4 of its cost: a frame's sections carry 14 attributes, so this is most of
    what storing a frame costs."""
    if isinstance(value, str) or (isinstance(value, np.ndarray) and value.dtype.kind in "OU"):
        data, ftype, mtype = np.array(value, dtype=_STR), _VSTR_FILE, _VSTR_MEM
    else:
        data = np.asarray(value)
        ftype = mtype = h5py.h5t.py_create(data.dtype)
    space = h5py.h5s.create_simple(data.shape) if data.shape else h5py.h5s.create(h5py.h5s.SCALAR)
    h5py.h5a.create(oid, name.encode(), ftype, space).write(data, mtype=mtype)


def _new_sections(parent: h5py.Group, name: str, sections: dict[str, Any], attrs: dict[str, str]) -> None:
    """Group `parent/name` of float64 datasets `sections` (each labelled as `_label` does) and
    text attributes `attrs`, by HDF5's own calls (what `create_group`, `create_dataset`, `_label`
    and `attrs[...]` write, at about 0.4 of their cost)."""
    gid = h5py.h5g.create(parent.id, name.encode())
    dcpl = h5py.h5p.create(h5py.h5p.DATASET_CREATE)
    dcpl.set_obj_track_times(False)  # as h5py's create_dataset
    for k, v in sections.items():
        a = np.ascontiguousarray(v, dtype=float)
        did = h5py.h5d.create(gid, k.encode(), _F64, h5py.h5s.create_simple(a.shape), dcpl=dcpl)
        if a.size:
            did.write(h5py.h5s.ALL, h5py.h5s.ALL, a)
        for an, av in units_for(k, a.ndim, a.shape[1] if a.ndim == 2 else None).items():
            _new_attr(did, an, av)
    for an, av in attrs.items():
        _new_attr(gid, an, str(av))


def now_iso() -> str:
    """Current local time, ISO 8601 with offset."""
    return _dt.datetime.now().astimezone().isoformat(timespec="milliseconds")


def camera_time_iso(date: str, time: str) -> str:
    """A Photron header's 'YYYY/M/D' + 'HH:MM:SS' as ISO 8601 with the offset of this machine's zone.

    The camera's clock carries no zone; it is taken to be the zone of the computer that registers
    the export (the camera PC), which is the best available. Unparseable values are kept verbatim.
    """
    text = f"{date} {time}".strip()
    for fmt in ("%Y/%m/%d %H:%M:%S", "%Y/%m/%d %H:%M:%S.%f", "%Y-%m-%d %H:%M:%S", "%Y/%m/%d"):
        try:
            naive = _dt.datetime.strptime(text, fmt)
        except ValueError:
            continue
        return naive.astimezone().isoformat()
    return text


def _version_of(dist: str) -> str:
    mod = sys.modules.get(dist)
    if mod is not None and getattr(mod, "__version__", None):
        return str(mod.__version__)
    try:
        from importlib.metadata import version

        return version(dist)
    except Exception:  # not installed: say so rather than fail a write
        return "not installed"


def provenance() -> dict[str, Any]:
    """Who wrote a record: time (with offset), command line, versions of labkit, numpy, torch, h5py."""
    return {"written_at": now_iso(), "command_line": shlex.join(sys.argv), "labkit_version": __version__,
            "numpy_version": np.__version__, "torch_version": _version_of("torch"), "h5py_version": h5py.__version__,
            "python_version": sys.version.split()[0]}


def sha256_file(path: str | Path) -> str:
    """Hex SHA-256 of a file (`labkit.fileutil.file_sha256`; this name stays for callers)."""
    return file_sha256(path)


def _to_attr(value: Any):
    if isinstance(value, (dict, list, tuple)) or value is None:
        return "json:" + jsonutil.dumps(value)
    if isinstance(value, Path):
        return str(value)
    return value


def _from_attr(value: Any):
    if isinstance(value, bytes):
        value = value.decode()
    elif isinstance(value, str):
        value.encode()  # h5py hands bytes that are not UTF-8 over as surrogates: UnicodeEncodeError
    if isinstance(value, str) and value.startswith("json:"):
        return json.loads(value[5:])
    if isinstance(value, np.generic):
        return value.item()
    return value


def attrs_dict(obj: h5py.HighLevelObject) -> dict[str, Any]:
    """An HDF5 object's attributes as plain Python values (JSON attrs decoded).

    SessionError naming the file, the object and the attribute when one does not decode (bytes
    that are not UTF-8, a `json:` value that is not JSON)."""
    out = {}
    for k, v in obj.attrs.items():
        try:
            out[k] = _from_attr(v)
        except ValueError as exc:  # UnicodeDecodeError and JSONDecodeError are ValueErrors
            name = getattr(obj, "name", None) or "/"
            try:
                where = f"{obj.file.filename}: "
            except (AttributeError, ValueError, RuntimeError):
                where = ""
            raise SessionError(f"{where}attribute {k!r} of {name} does not decode ({exc}); the session file "
                               f"is damaged{_check_hint(where[:-2]) if where else ''}") from None
    return out


def _check_hint(path: str | Path) -> str:
    return f" (check it with 'labkit session check {path}')"


# the types h5py raises when it reads an object the file's structure does not hold as expected
_H5_ERRORS = (KeyError, TypeError, ValueError, AttributeError, IndexError, RuntimeError, OSError)


def _raised_by_h5py(exc: BaseException) -> bool:
    """Whether `exc` was raised inside h5py (its innermost traceback frame is h5py code), not by labkit."""
    tb = exc.__traceback__
    if tb is None:
        return False
    while tb.tb_next is not None:
        tb = tb.tb_next
    return str(tb.tb_frame.f_globals.get("__name__", "")).startswith("h5py")


def _kind(obj: Any) -> str:
    """'a group', 'a dataset', ... for messages."""
    if isinstance(obj, h5py.Group):
        return "a group"
    if isinstance(obj, h5py.Dataset):
        return "a dataset"
    return f"a {type(obj).__name__}"


def _member(gid: h5py.h5g.GroupID, where: str, name: str, want: int = h5py.h5o.TYPE_GROUP) -> str | None:
    """What is wrong with member `name` of the group `gid` (at path `where`) as a hard link to a
    group (or, with `want` h5o.TYPE_DATASET, a dataset); None if fine. Reads link and object headers
    only, through h5py's low-level API (a tenth of the high-level one's cost per member)."""
    label = f"'{(where + '/' + name).strip('/')}'"
    expected = "a group" if want == h5py.h5o.TYPE_GROUP else "a dataset"
    bname = name.encode()
    if not gid.links.exists(bname):
        return f"no {label} {'group' if want == h5py.h5o.TYPE_GROUP else 'dataset'}"
    link = gid.links.get_info(bname)
    if link.type == h5py.h5l.TYPE_SOFT:
        return f"{label} is a soft link to {gid.links.get_val(bname).decode(errors='replace')}, expected {expected}"
    if link.type != h5py.h5l.TYPE_HARD:
        return f"{label} is an external link, expected {expected}"
    kind = h5py.h5o.get_info(gid, bname).type
    if kind != want:
        shown = {h5py.h5o.TYPE_GROUP: "a group", h5py.h5o.TYPE_DATASET: "a dataset",
                 h5py.h5o.TYPE_NAMED_DATATYPE: "a committed datatype"}.get(kind, "an object of unknown type")
        return f"{label} is {shown}, expected {expected}"
    return None


def _names(gid: h5py.h5g.GroupID) -> list[str]:
    """The member names of a group (low-level: no high-level objects made)."""
    return [n.decode() if isinstance(n, bytes) else n for n in gid]


GROUPS = ("recordings", "calibration", "measurements", "reconstruction")
_OPTIONAL_GROUPS = ("settings", "evaluation")
_TEXT_LOGS = ("journal", "pending")
_ROOT_TEXT = ("name", "rig_yaml", "provenance")  # the ones labkit reads back
# run columns labkit reads, and the dtype kinds each may have (numpy kind letters)
_RUN_COLUMNS = {"frame": "iuf", "ok": "biuf", "reason": "OSU", "t_s": "iuf", "volume_mm3": "iuf", "iou": "iuf",
                "true_volume_mm3": "iuf", "area_mm2": "iuf", "checks": "biu"}


def structure_problems(f: h5py.File, first_only: bool = False) -> list[tuple[str, str]]:
    """(where, what) for each break of the layout labkit relies on to read a session (module docstring):
    the file's text attributes are scalar text, the four top-level groups exist and are groups,
    /settings and /evaluation are groups when present, /journal and /pending are 1-D text datasets;
    the members of /recordings, /calibration, /measurements and /settings are groups;
    /reconstruction/<rec>/<run> are groups whose known columns are 1-D datasets of the right kind
    and of one length (with a 'frame' column), and whose `<run>_contours` is a group.

    Reads link, object and attribute headers only (no data, no attribute values, not the frames of
    a run), so opening a session with a run of 1000 frames costs about what an empty one does.
    Attribute values that do not decode are found where they are read (`attrs_dict`) and by
    `labkit session check`. `first_only`: stop at the first problem.
    """
    out: list[tuple[str, str]] = []
    D = h5py.h5o.TYPE_DATASET

    def add(where: str, what: str | None) -> bool:
        if what:
            out.append((where, what))
        return bool(what) and first_only

    for k in _ROOT_TEXT:
        if h5py.h5a.exists(f.id, k.encode()):
            aid = h5py.h5a.open(f.id, k.encode())
            if aid.get_type().get_class() != h5py.h5t.STRING or \
                    aid.get_space().get_simple_extent_type() != h5py.h5s.SCALAR:
                shape = f"an array of shape {aid.shape}" if aid.shape else "a scalar"
                if add("/", f"attribute {k!r} of / is {shape} of {aid.dtype}, expected text"):
                    return out
    fid = f.id
    top = set()
    for name in GROUPS + _OPTIONAL_GROUPS:
        if name in _OPTIONAL_GROUPS and not fid.links.exists(name.encode()):
            continue
        what = _member(fid, "", name)
        if add(name, what):
            return out
        if what is None:
            top.add(name)
    for name in _TEXT_LOGS:
        if not fid.links.exists(name.encode()):
            continue
        what = _member(fid, "", name, D)
        if what is None:
            ds = h5py.h5d.open(fid, name.encode())
            dtype = ds.dtype
            if len(ds.shape) != 1 or not h5py.check_string_dtype(dtype):
                what = f"'{name}' is a {len(ds.shape)}-D dataset of {dtype}, expected 1-D text (one JSON object per entry)"
        if add(name, what):
            return out
    for parent in ("recordings", "calibration", "measurements", "settings"):
        if parent not in top:
            continue
        gid = h5py.h5g.open(fid, parent.encode())
        for name in _names(gid):
            if add(f"{parent}/{name}", _member(gid, parent, name)):
                return out
    if "reconstruction" not in top:
        return out
    recon = h5py.h5g.open(fid, b"reconstruction")
    for rid in _names(recon):
        if add(f"reconstruction/{rid}", _member(recon, "reconstruction", rid)) or \
                (out and out[-1][0] == f"reconstruction/{rid}"):
            if first_only:
                return out
            continue
        rg = h5py.h5g.open(recon, rid.encode())
        for run in _names(rg):
            where = f"reconstruction/{rid}/{run}"
            what = _member(rg, f"reconstruction/{rid}", run)
            if add(where, what):
                return out
            if what is None and run.endswith("_contours"):
                for w2, what2 in _ragged_problems(h5py.h5g.open(rg, run.encode()), where):
                    if add(w2, what2):
                        return out
            if what is not None or run.endswith("_contours"):
                continue
            g = h5py.h5g.open(rg, run.encode())
            lengths: dict[str, int] = {}
            for col in _names(g):
                kinds = _RUN_COLUMNS.get(col)
                if kinds is None:
                    continue
                what = _member(g, where, col, D)
                if what is None:
                    ds = h5py.h5d.open(g, col.encode())
                    dtype, shape = ds.dtype, ds.shape
                    if len(shape) != 1 or dtype.kind not in kinds or \
                            (dtype.kind == "O" and not h5py.check_string_dtype(dtype)):
                        what = (f"'{where}/{col}' is a {len(shape)}-D dataset of {dtype}, expected one "
                                f"{'text' if col == 'reason' else 'number'} per frame")
                    else:
                        lengths[col] = shape[0]
                if add(f"{where}/{col}", what):
                    return out
            if any(w.startswith(f"{where}/") for w, _ in out):
                continue
            if lengths and "frame" not in lengths:
                what = f"'{where}' has columns ({', '.join(sorted(lengths))}) but no 'frame'"
                if add(f"{where}/frame", what):
                    return out
            elif len(set(lengths.values())) > 1:
                if add(where, f"the columns of '{where}' differ in length ({lengths})"):
                    return out
    return out


def _ragged_problems(gid: h5py.h5g.GroupID, where: str) -> list[tuple[str, str]]:
    """Breaks of the ragged sections layout in `<run>_contours` (headers only): 'frame' a 1-D
    number and 'mesh' a 1-D text dataset of one length, each `<name>_index` an (entries, 2)
    integer dataset beside a dataset `<name>` of points. A group per frame (format 2) is not
    looked into (`labkit session check` reads it)."""
    D = h5py.h5o.TYPE_DATASET
    if not gid.links.exists(b"frame"):
        return []
    out = []
    lengths = {}
    for col, kinds, what in (("frame", "iu", "integers"), ("mesh", "OS", "text")):
        bad = _member(gid, where, col, D)
        if bad is None:
            ds = h5py.h5d.open(gid, col.encode())
            if len(ds.shape) != 1 or ds.dtype.kind not in kinds or \
                    (ds.dtype.kind == "O" and not h5py.check_string_dtype(ds.dtype)):
                bad = f"'{where}/{col}' is a {len(ds.shape)}-D dataset of {ds.dtype}, expected 1-D {what} (one per entry)"
            else:
                lengths[col] = ds.shape[0]
        if bad:
            out.append((f"{where}/{col}", bad))
    if out:
        return out
    if len(set(lengths.values())) > 1:
        return [(where, f"'frame' and 'mesh' of '{where}' differ in length ({lengths})")]
    for name in _names(gid):
        if not name.endswith(_INDEX):
            continue
        bad = _member(gid, where, name, D) or _member(gid, where, name[:-len(_INDEX)], D)
        if bad is None:
            ds = h5py.h5d.open(gid, name.encode())
            pts = h5py.h5d.open(gid, name[:-len(_INDEX)].encode())
            if ds.shape != (lengths["frame"], 2) or ds.dtype.kind not in "iu":
                bad = (f"'{where}/{name}' is a dataset of shape {ds.shape} and {ds.dtype}, expected "
                       f"({lengths['frame']}, 2) integers ([start, stop) rows per entry)")
            elif len(pts.shape) < 1 or pts.dtype.kind != "f":
                bad = (f"'{where}/{name[:-len(_INDEX)]}' is a {len(pts.shape)}-D dataset of {pts.dtype}, "
                       "expected rows of numbers (the points its index names)")
        if bad:
            out.append((f"{where}/{name}", bad))
    return out


# attributes of a recording and the Python types their decoded values must have
_REC_TYPES = (("files", list, "a JSON list of file names"), ("sizes", dict, "a JSON object (file -> bytes)"),
              ("sha256", dict, "a JSON object (file -> checksum)"), ("header", dict, "a JSON object (the header)"),
              ("leds", dict, "a JSON object"), ("extra", dict, "a JSON object"), ("substrate", str, "text"),
              ("protocol_step", str, "text"), ("recorded_at", str, "text"), ("registered_at", str, "text"),
              ("frames_file", str, "a path (text)"), ("format", str, "the reader's name (text)"))


def _format_version(value: Any) -> int | None:
    """format_version as an int, or None when it is not an integer-like scalar (text, array, NaN, 2.5, bool)."""
    if isinstance(value, np.ndarray):
        if value.shape != ():
            return None
        value = value[()]
    if isinstance(value, (bool, np.bool_)):
        return None
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)) and np.isfinite(value) and float(value).is_integer() \
            and abs(value) < 2 ** 53:
        return int(value)
    return None


def _shown(value: Any) -> str:
    """A stored value described for a message: its type and a short repr."""
    if isinstance(value, np.ndarray):
        return f"an array of shape {value.shape} ({value.dtype})"
    if isinstance(value, h5py.Empty):
        return "empty (no value)"
    text = repr(value)
    text = text if len(text) <= 40 else text[:37] + "..."
    return f"{text} ({type(value).__name__})"


def _append_str(f: h5py.File, name: str, text: str) -> None:
    if name not in f:
        _label(f.create_dataset(name, shape=(0,), maxshape=(None,), dtype=_STR, chunks=(256,)))
    ds = f[name]
    ds.resize((ds.shape[0] + 1,))
    ds[-1] = text


class Session:
    """An open session file. Reads go straight to the file; writes go through `transaction()`.

    Parameters
    ----------
    path : str or Path
        An existing session file (create one with `Session.create`).
    """

    def __init__(self, path: str | Path):
        self.path = Path(path)
        if not self.path.exists():
            raise SessionError(f"{self.path}: session file not found (create it with 'labkit session new')")
        self._damage: SessionError | None = None
        try:
            with self.read(check=False) as f:
                version = f.attrs.get("format_version")
                problems = structure_problems(f, first_only=True)
        except OSError as exc:
            raise SessionError(f"{self.path}: not a readable HDF5 file ({exc})") from None
        if version is None:
            raise SessionError(f"{self.path}: HDF5 file has no 'format_version'; not a labkit session")
        number = _format_version(version)
        if number is None:
            raise SessionError(f"{self.path}: format_version is {_shown(version)}, expected an integer "
                               f"({', '.join(map(str, READABLE_VERSIONS))}); not a labkit session")
        if number > FORMAT_VERSION:
            raise SessionError(f"{self.path}: format_version {number} is newer than this labkit "
                               f"({__version__}) understands ({FORMAT_VERSION}); upgrade labkit")
        if number not in READABLE_VERSIONS:
            raise SessionError(f"{self.path}: format_version {number} is not one labkit ever wrote "
                               f"({', '.join(map(str, READABLE_VERSIONS))}); not a labkit session")
        if problems:
            # kept, not raised: `labkit session check` still opens the file to name every problem;
            # every read and write through this object refuses it (read(check=False) excepted)
            self._damage = self._damaged(problems[0][1], top=problems[0][0] in GROUPS)

    def _damaged(self, what: str, top: bool = False) -> SessionError:
        """The one-line error for a damaged file: what is wrong, and the command that lists it all."""
        verdict = "not a labkit session" if top else "the session file is damaged"
        return SessionError(f"{self.path}: {what}; {verdict}{_check_hint(self.path)}")

    @contextlib.contextmanager
    def _h5py_errors(self, doing: str) -> Iterator[None]:
        """Turn an error that h5py raised (a damaged object, attribute or link) into a SessionError
        naming the file; errors raised by labkit's own code pass through unchanged."""
        try:
            yield
        except SessionError:
            raise
        except _H5_ERRORS as exc:
            if not _raised_by_h5py(exc):
                raise
            text = str(exc).strip().strip('"') or type(exc).__name__
            raise self._damaged(f"{doing}: h5py could not read an object ({type(exc).__name__}: {text})") from exc

    # ------------------------------------------------------------- create / transact
    @classmethod
    def create(cls, path: str | Path, name: str | None = None, rig_yaml: str = "",
               exist_ok: bool = False) -> "Session":
        """Create a new, empty session file (atomically) and open it."""
        path = Path(path)
        if path.exists():
            if exist_ok:
                return cls(path)
            raise SessionError(f"{path}: already exists; open it, or choose another name")
        path.parent.mkdir(parents=True, exist_ok=True)
        with atomic_path(path) as tmp, h5py.File(tmp, "w", **store.CREATE_OPTIONS) as f:
            f.attrs["format_version"] = FORMAT_VERSION
            f.attrs["labkit_version"] = __version__
            f.attrs["name"] = name or path.stem
            f.attrs["created"] = now_iso()
            f.attrs["rig_yaml"] = rig_yaml
            f.attrs["about"] = ABOUT
            f.attrs["provenance"] = _to_attr(provenance())
            for g in ("recordings", "calibration", "measurements", "reconstruction"):
                f.create_group(g)
        return cls(path)

    @contextlib.contextmanager
    def transaction(self, lock_timeout_s: float | None = None) -> Iterator[h5py.File]:
        """Open the session for writing; all changes land together when the block ends.

        An exception inside the block (or a killed process) leaves the file as it was before
        (labkit.io.store: the changes are journaled, then applied in place). Another writer
        holding the file is waited for up to `lock_timeout_s` (default LABKIT_LOCK_TIMEOUT_S,
        600 s), then SessionError names it.
        """
        if self._damage is not None:
            raise self._damage
        with store.writer_lock(self.path, lock_timeout_s):
            store.recover(self.path)
            pf = store.PagedFile(self.path)
            try:
                with self._h5py_errors("writing"), h5py.File(pf, "r+") as f:
                    yield f
                    f.flush()
                pf.commit(lock_timeout_s)
            finally:
                pf.close()

    @contextlib.contextmanager
    def read(self, check: bool = True) -> Iterator[h5py.File]:
        """Open the session read-only: a consistent file, even while a writer commits (a commit
        being applied in place is waited for; what a killed writer left is recovered first).

        A file whose structure is damaged (`structure_problems`, found at open) is refused with a
        SessionError, and so is an error h5py raises while the block reads; `check=False` opens it
        anyway (for `labkit session check`)."""
        if check and getattr(self, "_damage", None) is not None:
            raise self._damage
        store.ensure_recovered(self.path)
        with store.reader_lock(self.path):
            if not check:
                with h5py.File(self.path, "r") as f:
                    yield f
                return
            with self._h5py_errors("reading"):
                try:
                    f = h5py.File(self.path, "r")
                except OSError as exc:
                    raise SessionError(f"{self.path}: not a readable HDF5 file ({exc})") from None
                with f:
                    yield f

    def compact(self) -> tuple[int, int]:
        """Rewrite the file without its free space; returns (bytes before, bytes after)."""
        if self._damage is not None:
            raise self._damage
        with store.writer_lock(self.path):
            store.recover(self.path)
            with store.reader_lock(self.path, exclusive=True), self._h5py_errors("compacting"):
                return store.compact(self.path)

    @property
    def info(self) -> dict[str, Any]:
        """The file's attributes (module docstring); the text ones are checked to be text."""
        with self.read() as f:
            d = attrs_dict(f)
        for k in ("name", "created", "rig_yaml", "labkit_version", "about"):
            if k in d and not isinstance(d[k], str):
                raise self._damaged(f"attribute {k!r} of / is {_shown(d[k])}, expected text")
        return d

    # ------------------------------------------------------------- recordings
    def recordings(self) -> list[dict[str, Any]]:
        """Every registered recording: its metadata dict with 'id' added, in registration order.

        'header_path_abs' (the header's absolute path) is computed from the stored relative path;
        format 1 files stored it.
        """
        with self.read() as f:
            return [self._rec_dict(k, g) for k, g in sorted(f["recordings"].items())]

    def recording(self, rec_id: str) -> dict[str, Any]:
        with self.read() as f:
            if rec_id not in f["recordings"]:
                known = ", ".join(sorted(f["recordings"])) or "none"
                raise SessionError(f"{self.path}: no recording {rec_id!r} (registered: {known})")
            return self._rec_dict(rec_id, f["recordings"][rec_id])

    def _rec_dict(self, rec_id: str, g: h5py.Group) -> dict[str, Any]:
        """A recording's attributes; alpha_deg and drop_index are None when unknown (absent; files
        written before stored NaN and -1 for that)."""
        d = {"id": rec_id, **attrs_dict(g)}

        def bad(key: str, expected: str) -> SessionError:
            return self._damaged(f"attribute {key!r} of recordings/{rec_id} is {_shown(d[key])}, expected {expected}")

        if not isinstance(d.get("header_path"), str):
            if "header_path" not in d:
                raise self._damaged(f"recordings/{rec_id} has no 'header_path' attribute")
            raise bad("header_path", "the export's path (text)")
        if "header_path_abs" in d and not isinstance(d["header_path_abs"], str):
            raise bad("header_path_abs", "a path (text)")
        for key, typ, expected in _REC_TYPES:
            if key in d and not isinstance(d[key], typ):
                raise bad(key, expected)
        a = d.get("alpha_deg")
        if a is not None and not (isinstance(a, (int, float)) and not isinstance(a, bool)):
            raise bad("alpha_deg", "a number (degrees)")
        d["alpha_deg"] = None if a is None or a != a else float(a)
        k = d.get("drop_index")
        if k is not None and not (isinstance(k, (int, float)) and not isinstance(k, bool)
                                  and k == k and abs(k) < 2 ** 53 and float(k).is_integer()):
            raise bad("drop_index", "an integer")
        d["drop_index"] = None if k is None or int(k) < 0 else int(k)
        if "header_path_abs" not in d:
            d["header_path_abs"] = str(self.resolve(d["header_path"]).resolve())
        return d

    def find_recording(self, header_path: str | Path) -> str | None:
        """Id of the recording registered from this header file, or None."""
        key = Path(header_path).resolve()
        for r in self.recordings():
            if self.export_path(r).resolve() == key or r["header_path_abs"] == str(key):
                return r["id"]
        return None

    def relpath(self, path: str | Path) -> str:
        """`path` relative to the session file's folder (as stored in the file)."""
        try:
            return os.path.relpath(Path(path).resolve(), self.path.parent.resolve())
        except ValueError:  # another drive on Windows: nothing relative exists
            return str(Path(path).resolve())

    def resolve(self, stored: str | Path) -> Path:
        """A path as stored in the file (relative to it, or absolute in older files) made absolute."""
        p = Path(stored)
        return p if p.is_absolute() else (self.path.parent / p)

    def export_path(self, rec: dict[str, Any]) -> Path:
        """Absolute path of a recording's header file (stored relative to the session; old files: absolute)."""
        p = self.resolve(rec["header_path"])
        if not p.exists() and rec.get("header_path_abs") and Path(rec["header_path_abs"]).exists():
            return Path(rec["header_path_abs"])  # format 1 file moved without its exports
        return p

    def add_recording(self, header_path: str | Path, metadata: dict[str, Any] | None = None,
                      copy_frames: bool = False, take_pending: bool = False) -> tuple[str, bool]:
        """Register a complete export. Returns (recording id, newly added).

        `metadata` keys substrate, alpha_deg, drop_index, protocol_step, leds and recorded_at get
        their own attributes; the rest goes to 'extra'. With `take_pending`, the oldest metadata
        queued by `expect()` is taken in the same transaction and overrides `metadata`.
        Idempotent: an export already registered (same header path and checksums) returns its id.
        A registered export whose files have changed since is an error (the record is kept).
        """
        from . import recording

        rec = recording.open(header_path)
        header_path = rec.header_path  # a Photron export registers by its header, given its .mraw
        files = [Path(p) for p in rec.files]
        sums = {p.name: sha256_file(p) for p in files}
        existing = self.find_recording(header_path)
        if existing is not None:
            old = self.recording(existing)
            if old.get("sha256") != sums:
                raise SessionError(f"{header_path}: already registered as {existing}, but its files changed "
                                   "since (checksums differ); the recorded data was not replaced")
            return existing, False
        rel = self.relpath(header_path)
        with self.transaction() as f:
            meta = dict(metadata or {})
            if take_pending:
                meta.update(self.pop_expected(f) or {})
            attrs = {
                "header_path": rel,
                "files": [p.name for p in files],
                "sizes": {p.name: p.stat().st_size for p in files},
                "sha256": sums,
                "header": rec.header.summary(),
                "format": rec.format,
                "registered_at": now_iso(),
                "substrate": str(meta.pop("substrate", "")),
                "alpha_deg": meta.pop("alpha_deg", None),     # None: unknown, not stored
                "drop_index": meta.pop("drop_index", None),
                "protocol_step": str(meta.pop("protocol_step", "")),
                "leds": meta.pop("leds", {}),
                "recorded_at": str(meta.pop("recorded_at", None) or camera_time_iso(rec.header.date, rec.header.time)),
                "extra": meta,
            }
            n = len(f["recordings"])
            rec_id = f"rec_{n + 1:05d}"
            while rec_id in f["recordings"]:
                n += 1
                rec_id = f"rec_{n + 1:05d}"
            g = f["recordings"].create_group(rec_id)
            if attrs["alpha_deg"] is not None:
                attrs["alpha_deg"] = float(attrs["alpha_deg"])
            if attrs["drop_index"] is not None:
                attrs["drop_index"] = int(attrs["drop_index"])
            for k, v in attrs.items():
                if v is not None:  # absent means unknown: no NaN or -1 stands in
                    g.attrs[k] = _to_attr(v)
            if copy_frames:
                ext = self._copy_frames(rec, rec_id)
                g.attrs["frames_file"] = os.path.relpath(ext, self.path.parent)
                g["frames"] = h5py.ExternalLink(os.path.relpath(ext, self.path.parent), "/frames")
        return rec_id, True

    def _copy_frames(self, rec, rec_id: str) -> Path:
        folder = self.path.with_suffix(".frames")
        folder.mkdir(exist_ok=True)
        target = folder / f"{rec_id}.h5"
        with atomic_path(target) as tmp, h5py.File(tmp, "w") as f:
            ds = f.create_dataset("frames", shape=(len(rec),) + rec.frame_shape, dtype=np.uint16,
                                  chunks=(1,) + rec.frame_shape, compression="lzf")
            _label(ds)
            for start, block in rec.iter_chunks(reuse=True):
                ds[start:start + len(block)] = block
        return target

    # ------------------------------------------------------------- journal / pending
    def journal_append(self, event: dict[str, Any]) -> None:
        """Append one event (a JSON-able dict; a 'time' is added) to /journal."""
        with self.transaction() as f:
            _append_str(f, "journal", jsonutil.dumps({"time": now_iso(), **event}))

    def journal(self) -> list[dict[str, Any]]:
        with self.read() as f:
            return [json.loads(s) for s in f["journal"].asstr()[:]] if "journal" in f else []

    def expect(self, metadata: dict[str, Any]) -> None:
        """Queue metadata for the next export that arrives (used by the protocol runner)."""
        with self.transaction() as f:
            _append_str(f, "pending", jsonutil.dumps(metadata))

    def pop_expected(self, f: h5py.File) -> dict[str, Any] | None:
        """Within a transaction: take the oldest queued metadata, or None."""
        if "pending" not in f or f["pending"].shape[0] == 0:
            return None
        items = list(f["pending"].asstr()[:])
        first = json.loads(items.pop(0))
        del f["pending"]
        _label(f.create_dataset("pending", data=np.array(items, dtype=object), maxshape=(None,), dtype=_STR,
                                chunks=(256,)))
        return first

    # ------------------------------------------------------------- results
    def write_group(self, where: str, arrays: dict[str, Any], attrs: dict[str, Any] | None = None,
                    replace: bool = True, units: dict[str, dict[str, Any]] | None = None) -> None:
        """Write a group of datasets and attributes (e.g. '/calibration/crosstalk') in one transaction.

        Provenance (time, command line, versions) is added to the attributes; every dataset gets
        units/description (and columns for known tables) from `units_for`, overridden per dataset
        by `units[name]` (e.g. {"T": {"units": "1", "description": "..."}}).
        """
        with self.transaction() as f:
            if where in f:
                if not replace:
                    raise SessionError(f"{self.path}: {where} exists already")
                del f[where]
            g = f.require_group(where)
            for k, v in arrays.items():
                _label(g.create_dataset(k, data=v), (units or {}).get(k))
            _set_attrs(g, attrs)

    def read_group(self, where: str) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        """Datasets (text as str) and attributes of a group written by `write_group`/`store_frame`."""
        with self.read() as f:
            if where not in f:
                raise SessionError(f"{self.path}: nothing stored at {where}")
            g = f[where]
            if not isinstance(g, h5py.Group):
                raise self._damaged(f"'{where.strip('/')}' is {_kind(g)}, expected a group")
            arrays = {k: (v.asstr()[()] if h5py.check_string_dtype(v.dtype) else v[()])
                      for k, v in g.items() if isinstance(v, h5py.Dataset)}
            return arrays, attrs_dict(g)

    def append_rows(self, where: str, row: dict[str, Any], attrs: dict[str, Any] | None = None) -> int:
        """Append one row of scalar metrics to the resizable datasets of group `where`.

        Returns the number of rows after the append. Prefer `store_frame` for reconstructed frames
        (one transaction for the row and the frame's contours).
        """
        with self.transaction() as f:
            g = f.require_group(where)
            for k, v in (attrs or {}).items():
                g.attrs[k] = _to_attr(v)
            return _put_row(g, row, None)

    def store_frame(self, where: str, row: dict[str, Any], contours: dict[str, np.ndarray] | None = None,
                    mesh: str | Path | None = None, run_attrs: dict[str, Any] | None = None) -> int:
        """Store one frame's results as one atomic unit; returns the number of frames in the run.

        `row` holds the frame's scalars ('frame' required; 'reason' text; 'ok' bool); `contours`
        its sections (name -> (k, 2) mm), appended to `<where>_contours` (module docstring) with
        the mesh path (stored relative to the session file). Idempotent: storing a frame that the
        run holds already replaces its row and contours, so a frame is never stored twice.
        """
        return self.store_frames(where, [(row, contours, mesh)], run_attrs)

    def store_frames(self, where: str, frames: list[tuple[dict[str, Any], dict | None, str | Path | None]],
                     run_attrs: dict[str, Any] | None = None) -> int:
        """`store_frame` for several frames (row, contours, mesh) in one transaction (all or none).

        Costs about what one frame's commit does plus the frames' data: each column and each
        section gets one append for all the frames (measured: 34 ms for 28 frames, 22 ms for one;
        BENCHMARKS.md "Session store")."""
        for row, _, _ in frames:
            if "frame" not in row:
                raise SessionError(f"{self.path}: store_frame at {where}: the row has no 'frame'")
        with self.transaction() as f:
            g = f.require_group(where)
            if run_attrs is not None or "written_at" not in g.attrs:
                _set_attrs(g, run_attrs)
            last = {int(row["frame"]): (row, contours, mesh) for row, contours, mesh in frames}  # of one frame, the last
            frames = list(last.values())
            n = _put_rows(g, [row for row, _, _ in frames]) if frames else (len(g["frame"]) if "frame" in g else 0)
            cw = f"{where}_contours"
            cg = f.get(cw)
            layout = _sections_layout(cg)
            if layout == "groups":  # a run begun by format 2: it keeps its layout
                for row, contours, mesh in frames:
                    name = f"frame_{int(row['frame']):05d}"
                    if name in cg:
                        del cg[name]
                    if contours is not None:
                        _new_sections(cg, name, contours, {"mesh": self.relpath(mesh) if mesh else "",
                                                           "reason": str(row.get("reason", ""))})
            elif layout == "ragged" or any(c is not None for _, c, _ in frames):
                if cg is None:
                    cg = f.create_group(cw)
                _put_sections(where, cg, [(int(row["frame"]), contours, self.relpath(mesh) if mesh else "")
                                       for row, contours, mesh in frames])
            return n

    def sections(self, where: str, frame: int) -> dict[str, np.ndarray] | None:
        """A stored frame's sections {name: array} of run `where` (None: the frame has none)."""
        with self.read() as f:
            return _frame_sections(f, where, int(frame))

    def section_meshes(self, where: str) -> dict[int, str]:
        """{frame: mesh file as stored (relative to the session file)} of run `where`'s frames
        that name a mesh; `resolve` turns one into a path."""
        with self.read() as f:
            return _section_meshes(f.get(f"{where}_contours"))

    def frame_status(self, where: str) -> "FrameStatus":
        """Which frames of a run are complete, partial (ok row without contours) or stored twice."""
        with self.read() as f:
            return _frame_status(f, where)

    def repair_run(self, where: str) -> list[int]:
        """Drop the rows of partial frames (and all but the last row of a frame stored twice).

        One transaction; returns the frame indices whose rows were dropped (to be redone). A run
        written by this labkit never needs it (frames are atomic); format_version 1 files can.
        """
        with self.read() as f:
            st = _frame_status(f, where)
        if st.clean:
            return []
        with self.transaction() as f:
            st = _frame_status(f, where)
            g = f[where]
            frames = g["frame"][()].astype(int)
            last = {int(fr): i for i, fr in enumerate(frames)}
            keep = np.array([int(fr) not in st.partial and last[int(fr)] == i for i, fr in enumerate(frames)], bool)
            for k in list(g):
                ds = g[k]
                if not isinstance(ds, h5py.Dataset) or ds.ndim != 1 or ds.shape[0] != len(frames):
                    continue
                data = ds[()][keep]
                ds.resize((int(keep.sum()),))
                if len(data):
                    ds[...] = data
            return sorted(st.partial | set(st.duplicates))


@dataclass
class FrameStatus:
    """Frames of a reconstruction run: `complete` (row and, when ok, contours), `partial`, `duplicates`."""

    complete: set[int] = field(default_factory=set)
    partial: set[int] = field(default_factory=set)
    duplicates: list[int] = field(default_factory=list)

    @property
    def clean(self) -> bool:
        return not self.partial and not self.duplicates


def _frame_status(f: h5py.File, where: str) -> FrameStatus:
    st = FrameStatus()
    if where not in f or "frame" not in f[where]:
        return st
    g = f[where]
    frames = g["frame"][()].astype(int)
    ok = g["ok"][()].astype(bool) if "ok" in g else np.ones(len(frames), bool)
    have = _sectioned_frames(f.get(f"{where}_contours"))
    seen: set[int] = set()
    for fr, good in zip(frames, ok):
        fr = int(fr)
        if fr in seen:
            st.duplicates.append(fr)
        seen.add(fr)
        if good and fr not in have:
            st.partial.add(fr)
    st.complete = seen - st.partial
    return st


def _set_attrs(g: h5py.Group, attrs: dict[str, Any] | None, stamp: bool = True) -> None:
    """Write `attrs` (and, with `stamp`, written_at, labkit_version and provenance) to `g`; an
    attribute whose stored value is already the same is not rewritten (HDF5 does not reliably reuse
    the space a rewritten attribute frees, so a commit writes only what changed)."""
    items = dict(attrs or {})
    changed = False
    for k, v in items.items():
        new = _to_attr(v)
        old = g.attrs.get(k)
        if isinstance(old, bytes):
            old = old.decode()
        if old is not None and type(old) is type(new) and _same(old, new):
            continue
        g.attrs[k] = new
        changed = True
    if stamp and (changed or "written_at" not in g.attrs):
        prov = provenance()
        g.attrs["written_at"] = prov["written_at"]
        g.attrs["labkit_version"] = __version__
        g.attrs["provenance"] = _to_attr(prov)


def _same(a: Any, b: Any) -> bool:
    try:
        return bool(np.all(np.asarray(a) == np.asarray(b))) and np.shape(a) == np.shape(b)
    except (TypeError, ValueError):
        return False


def _default_for(dtype: np.dtype):
    if h5py.check_string_dtype(dtype):
        return ""
    if dtype.kind == "f":
        return np.nan
    if dtype.kind == "b":
        return False
    return 0


def _append(ds: h5py.Dataset, values: Any) -> tuple[int, int]:
    """Append `values` (along the first axis) to a resizable dataset; returns the rows [start, stop)
    they went to. By HDF5's own calls: h5py's resize and slice assignment cost about 0.4 ms a
    dataset, and a commit appends to about 40."""
    n, rest = ds.shape[0], ds.shape[1:]
    dtype = ds.dtype
    arr = _converted(ds.name, dtype, values)
    m = len(arr)
    if not m:
        return n, n
    if arr.shape[1:] != rest:
        raise SessionError(f"{ds.name} holds rows of shape {rest}, not {arr.shape[1:]}")
    did = ds.id
    did.set_extent((n + m,) + rest)
    fspace = did.get_space()
    fspace.select_hyperslab((n,) + (0,) * len(rest), (m,) + rest)
    text = h5py.check_string_dtype(dtype) is not None
    did.write(h5py.h5s.create_simple(arr.shape), fspace, arr, mtype=_VSTR_MEM if text else h5py.h5t.py_create(dtype))
    return n, n + m


def _converted(name: str, dtype: np.dtype, values: Any) -> np.ndarray:
    """`values` as an array of a dataset's `dtype`, or SessionError naming what does not fit:
    text must be str (bytes are decoded as UTF-8), integers whole numbers (no NaN, no None)."""
    if h5py.check_string_dtype(dtype) is not None:
        out = []
        for v in values:
            if isinstance(v, (bytes, np.bytes_)):
                v = bytes(v).decode("utf-8", errors="replace")
            if not isinstance(v, str):
                raise SessionError(f"{name} holds text; {v!r} ({type(v).__name__}) is not")
            out.append(v)
        return np.array(out, dtype=object)
    try:
        if dtype.kind in "fb":
            return np.ascontiguousarray(values, dtype=dtype)
        raw = np.asarray(values)
        if raw.dtype.kind == "f" and raw.size and not (np.isfinite(raw).all() and (raw == np.round(raw)).all()):
            raise SessionError(f"{name} holds whole numbers; {raw[~(np.isfinite(raw) & (raw == np.round(raw)))][0]!r} "
                               "is not")
        return np.ascontiguousarray(raw.astype(dtype, casting="unsafe" if raw.dtype.kind in "biuf" else "same_kind"))
    except (TypeError, ValueError) as exc:
        raise SessionError(f"{name} holds {dtype} values; {exc}") from None


_INDEX = "_index"  # suffix of a section's (entries, 2) [start, stop) rows


def _sections_layout(cg: h5py.Group | None) -> str:
    """How a run's `<run>_contours` holds its frames' sections: 'ragged' (format 3: one dataset of
    points per section for the whole run, indexed per frame), 'groups' (format 2: a group per
    frame), or 'empty'."""
    if cg is None:
        return "empty"
    if "frame" in cg:
        return "ragged"
    return "groups" if len(cg) else "empty"


def _section_names(cg: h5py.Group) -> list[str]:
    return [k[:-len(_INDEX)] for k in cg if k.endswith(_INDEX) and k[:-len(_INDEX)] in cg]


def _put_sections(where: str, cg: h5py.Group, items: list[tuple[int, dict | None, str]]) -> None:
    """Store frames' sections in run `where`'s ragged layout (module docstring): `items` (frame,
    {name: array of rows} or None for a frame stored without sections, mesh path as stored). A
    frame stored before gets its new sections (its index rows point at them; the old points stay
    in the file), one now without sections loses its entry. An empty array stores no rows."""
    if "frame" not in cg:
        f = cg.file
        if _format_version(f.attrs.get("format_version")) != FORMAT_VERSION:
            f.attrs["format_version"] = FORMAT_VERSION  # the file now holds a format 3 run
        for k, dtype in (("frame", np.int64), ("mesh", _STR)):
            _label(cg.create_dataset(k, shape=(0,), maxshape=(None,), dtype=dtype, chunks=(1024,)),
                   {"description": "frame index of each entry" if k == "frame" else
                    "mesh file of each entry, relative to the session file ('' none)"})
    n = cg["frame"].shape[0]
    stored = cg["frame"][()].astype(int) if n else np.zeros(0, int)
    at = {int(fr): i for i, fr in enumerate(stored)}
    gone = [at[fr] for fr, sec, _ in items if sec is None and fr in at]
    if gone:
        _drop_entries(cg, gone)
        n = cg["frame"].shape[0]
        stored = cg["frame"][()].astype(int) if n else np.zeros(0, int)
        at = {int(fr): i for i, fr in enumerate(stored)}
    items = [it for it in items if it[1] is not None]
    if not items:
        return
    names = _section_names(cg)
    for _, sec, _ in items:
        names += [k for k in sec if k not in names]
    new = [it for it in items if it[0] not in at]
    old = [it for it in items if it[0] in at]
    for name in names:
        arrays = [_rows(where, name, sec[name]) if name in sec else None for _, sec, _ in items]
        shaped = [a for a in arrays if a is not None and a.size] or [a for a in arrays if a is not None]
        if name in cg and cg[name].shape[0] == 0 and shaped and cg[name].shape[1:] != shaped[0].shape[1:]:
            del cg[name]  # it holds no rows yet: it takes the shape of the first that has some
        if name not in cg:
            rest = shaped[0].shape[1:]
            _label(cg.create_dataset(name, shape=(0,) + rest, maxshape=(None,) + rest, dtype=float,
                                     chunks=(max(1, 1024 // max(1, int(np.prod(rest)))),) + rest))
        if name + _INDEX not in cg:
            _label(cg.create_dataset(name + _INDEX, data=np.zeros((n, 2), np.int64), maxshape=(None, 2),
                                     chunks=(512, 2)),
                   {"columns": np.array(["start", "stop"], dtype=object), "units": np.array(["1", "1"], dtype=object),
                    "description": f"rows [start, stop) of {name} holding each entry's {name}"})
        ds, ix = cg[name], cg[name + _INDEX]
        end = ds.shape[0]
        present = [a for a in arrays if a is not None and a.size]
        for a in present:
            if a.shape[1:] != ds.shape[1:]:
                raise SessionError(f"{where}_contours/{name} holds rows of shape {ds.shape[1:]}; a frame's "
                                   f"{name} has rows of shape {a.shape[1:]}")
        if present:
            _append(ds, np.concatenate(present) if len(present) > 1 else present[0])
        spans, pos = [], end
        for a in arrays:
            k = len(a) if a is not None and a.size else 0
            spans.append((pos, pos + k))
            pos += k
        by_frame = dict(zip([it[0] for it in items], spans))
        if new:
            _append(ix, np.array([by_frame[fr] for fr, _, _ in new], np.int64).reshape(-1, 2))
        for fr, _, _ in old:
            ix[at[fr]] = by_frame[fr]
    if new:
        _append(cg["frame"], np.array([fr for fr, _, _ in new], np.int64))
        _append(cg["mesh"], [mesh for _, _, mesh in new])
    for fr, _, mesh in old:
        cg["mesh"][at[fr]] = mesh


def _rows(where: str, name: str, value: Any) -> np.ndarray:
    """A frame's section as a float array of rows (at least 1-D), or SessionError."""
    try:
        a = np.asarray(value, float)
    except (TypeError, ValueError) as exc:
        raise SessionError(f"{where}: section {name!r} is not an array of numbers ({exc})") from None
    if a.ndim == 0:
        raise SessionError(f"{where}: section {name!r} is a single number, expected an array of rows")
    return a


def _drop_entries(cg: h5py.Group, drop: list[int]) -> None:
    """Remove entries (positions) from the ragged layout's per-entry datasets (rare: a frame
    stored again as flagged); the points they indexed stay until `compact`."""
    keep = np.ones(cg["frame"].shape[0], bool)
    keep[drop] = False
    for k in ["frame", "mesh"] + [name + _INDEX for name in _section_names(cg)]:
        ds = cg[k]
        data = ds.asstr()[()] if h5py.check_string_dtype(ds.dtype) else ds[()]
        data = data[keep]
        ds.resize((len(data),) + ds.shape[1:])
        if len(data):
            ds[...] = data


def _sectioned_frames(cg: h5py.Group | None) -> set[int]:
    """The frames that have sections stored in `<run>_contours` (either layout)."""
    layout = _sections_layout(cg)
    if layout == "ragged":
        return {int(x) for x in cg["frame"][()]}
    if layout == "groups":
        return {int(k.rsplit("_", 1)[-1]) for k in cg if k.startswith("frame_")}
    return set()


def _frame_sections(f: h5py.File, where: str, frame: int) -> dict[str, np.ndarray] | None:
    cg = f.get(f"{where}_contours")
    layout = _sections_layout(cg)
    if layout == "groups":
        g = cg.get(f"frame_{frame:05d}")
        return {k: v[()] for k, v in g.items() if isinstance(v, h5py.Dataset)} if g is not None else None
    if layout != "ragged":
        return None
    hits = np.flatnonzero(cg["frame"][()].astype(int) == frame)
    if not len(hits):
        return None
    i = int(hits[-1])
    out = {}
    for name in _section_names(cg):
        a, b = (int(x) for x in cg[name + _INDEX][i])
        pts = cg[name]
        if not 0 <= a <= b <= pts.shape[0]:
            raise SessionError(f"{f.filename}: {cg.name}/{name}{_INDEX} gives frame {frame} the rows "
                               f"[{a}, {b}) of {pts.shape[0]}; run `labkit session check`")
        out[name] = pts[a:b]
    return out


def _section_meshes(cg: h5py.Group | None) -> dict[int, str]:
    layout = _sections_layout(cg)
    out: dict[int, str] = {}
    if layout == "ragged":
        for fr, mesh in zip(cg["frame"][()], cg["mesh"][()]):
            mesh = mesh.decode("utf-8", errors="replace") if isinstance(mesh, bytes) else str(mesh)
            if mesh:
                out[int(fr)] = mesh
    elif layout == "groups":
        for k, g in cg.items():
            if k.startswith("frame_") and isinstance(g, h5py.Group):
                mesh = g.attrs.get("mesh", "")
                mesh = mesh.decode(errors="replace") if isinstance(mesh, bytes) else mesh
                if isinstance(mesh, str) and mesh:
                    out[int(k.rsplit("_", 1)[-1])] = mesh
    return out


def _put_row(g: h5py.Group, row: dict[str, Any], frame: int | None) -> int:
    """Write `row` into the equal-length column datasets of `g`; returns the number of rows.

    With `frame` given and already present, its row is overwritten; otherwise the row is appended.
    Columns missing from `row` get a default (NaN, '', 0, False) so every column keeps one length.
    """
    return _put_rows(g, [row], by_frame=frame is not None)


def _put_rows(g: h5py.Group, rows: list[dict[str, Any]], by_frame: bool = True) -> int:
    """Write `rows` into the equal-length column datasets of `g`; returns the number of rows.

    With `by_frame`, a row whose 'frame' the group holds already overwrites that frame's (last)
    row, and of rows given for one frame the last wins; the others are appended together, one
    resize and one write per column whatever their number, so a commit of k frames costs about
    what one frame's costs. Columns missing from a row get a default (NaN, '', 0, False) so every
    column keeps one length; a column first seen in `rows` is created with defaults before.
    """
    cols = _columns(g)
    n = cols["frame"].shape[0] if "frame" in cols else max((d.shape[0] for d in cols.values()), default=0)
    if by_frame:
        rows = list({int(r["frame"]): r for r in rows}.values())  # one row per frame, the last given
    at: dict[int, int] = {}  # frame -> index of its stored row
    if by_frame and n and "frame" in cols and rows:
        stored = cols["frame"][()].astype(int)
        for i in np.flatnonzero(np.isin(stored, [int(r["frame"]) for r in rows])):
            at[int(stored[i])] = int(i)  # ascending: the last stored row of a frame wins
    for row in rows:
        for k, v in row.items():
            if k not in cols:
                dtype = _STR if isinstance(v, str) else np.asarray(v).dtype
                ds = cols[k] = g.create_dataset(k, shape=(n,), maxshape=(None,), dtype=dtype, chunks=(1024,))
                if n:
                    ds[...] = _default_for(ds.dtype)
                _label(ds)
    new = []
    for row in rows:
        idx = at.get(int(row["frame"])) if by_frame else None
        if idx is None:
            new.append(row)
            continue
        for k, v in row.items():
            cols[k][idx] = v
    if not new:
        return n
    for k, ds in cols.items():
        if ds.shape[0] == n:
            default = _default_for(ds.dtype)
            _append(ds, [r[k] if k in r else default for r in new])
    return n + len(new)


def _columns(g: h5py.Group) -> dict[str, h5py.Dataset]:
    """The 1-D datasets of a run's group by name (each opened once)."""
    out = {}
    for name in g.id:  # h5o.open rather than g[name]: a third of the cost, for ~30 columns a commit
        oid = h5py.h5o.open(g.id, name)
        if isinstance(oid, h5py.h5d.DatasetID) and oid.rank == 1:
            out[name.decode()] = h5py.Dataset(oid)
    return out
