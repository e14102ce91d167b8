"""The HDF5 session store: one file per capture session.

Layout (format_version 1; documented in README.md, "The session file"):

    /                       attrs: format_version, labkit_version, name, created, rig_yaml
    /recordings/rec_00001   one group per registered export; attrs hold the metadata (JSON for
                            nested values), the export's file paths, sizes and SHA-256 checksums
                            and the header summary; frames stay in the export unless copied,
                            then /recordings/rec_00001/frames is an external link to
                            NAME.frames/rec_00001.h5
    /journal                (n,) JSON strings: protocol runner events, append-only
    /pending                (n,) JSON strings: metadata of protocol steps waiting for an export
    /calibration/<name>     datasets + attrs (provenance: time, source recordings, labkit version)
    /measurements/<rec_id>  per-recording measurement datasets + attrs
    /reconstruction/<rec_id>/<run>  per-frame metric datasets (resizable), attrs: provenance

Crash safety: every change is a transaction. The file is copied to a hidden temporary beside it,
changed there, flushed, fsynced and renamed over the original (`os.replace` is atomic), so the
file at the session path is at every instant a complete, closed HDF5 file holding every completed
record; a writer killed mid-transaction loses only that transaction. Session files hold metadata
and metrics only (kilobytes to a few MB), so the copy is cheap; frame copies go to external files
for that reason. A lock file keeps two writers from interleaving.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import fcntl
import hashlib
import json
import os
import shutil
from pathlib import Path
from typing import Any, Iterator

import h5py
import numpy as np

from .. import __version__
from ..errors import SessionError

FORMAT_VERSION = 1
_STR = h5py.string_dtype()


def now_iso() -> str:
    """Current local time, ISO 8601 with offset."""
    return _dt.datetime.now().astimezone().isoformat(timespec="milliseconds")


def sha256_file(path: str | Path, bufsize: int = 8 * 2**20) -> str:
    """Hex SHA-256 of a file, read in 8 MiB blocks."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(bufsize):
            h.update(block)
    return h.hexdigest()


def _to_attr(value: Any):
    if isinstance(value, (dict, list, tuple)) or value is None:
        return "json:" + json.dumps(value)
    if isinstance(value, Path):
        return str(value)
    return value


def _from_attr(value: Any):
    if isinstance(value, bytes):
        value = value.decode()
    if isinstance(value, str) and value.startswith("json:"):
        return json.loads(value[5:])
    if isinstance(value, np.generic):
        return value.item()
    return value


def attrs_dict(obj: h5py.HighLevelObject) -> dict[str, Any]:
    """An HDF5 object's attributes as plain Python values (JSON attrs decoded)."""
    return {k: _from_attr(v) for k, v in obj.attrs.items()}


def _append_str(f: h5py.File, name: str, text: str) -> None:
    if name not in f:
        f.create_dataset(name, shape=(0,), maxshape=(None,), dtype=_STR, chunks=(256,))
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
        try:
            with h5py.File(self.path, "r") as f:
                version = f.attrs.get("format_version")
        except OSError as exc:
            raise SessionError(f"{self.path}: not a readable HDF5 file ({exc})") from None
        if version is None:
            raise SessionError(f"{self.path}: HDF5 file has no 'format_version'; not a labkit session")
        if int(version) > FORMAT_VERSION:
            raise SessionError(f"{self.path}: format_version {int(version)} is newer than this labkit "
                               f"({__version__}) understands ({FORMAT_VERSION}); upgrade labkit")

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
        tmp = path.with_name(f".{path.name}.new")
        with h5py.File(tmp, "w") as f:
            f.attrs["format_version"] = FORMAT_VERSION
            f.attrs["labkit_version"] = __version__
            f.attrs["name"] = name or path.stem
            f.attrs["created"] = now_iso()
            f.attrs["rig_yaml"] = rig_yaml
            for g in ("recordings", "calibration", "measurements", "reconstruction"):
                f.create_group(g)
        os.replace(tmp, path)
        return cls(path)

    @contextlib.contextmanager
    def transaction(self) -> Iterator[h5py.File]:
        """Open the session for writing; all changes land together when the block ends.

        An exception inside the block (or a killed process) leaves the file as it was before.
        """
        lock_path = self.path.with_name(f".{self.path.name}.lock")
        tmp = self.path.with_name(f".{self.path.name}.txn")
        with open(lock_path, "a") as lock:
            fcntl.flock(lock, fcntl.LOCK_EX)
            try:
                shutil.copyfile(self.path, tmp)
                try:
                    with h5py.File(tmp, "r+") as f:
                        yield f
                        f.flush()
                    with open(tmp, "rb+") as fh:
                        os.fsync(fh.fileno())
                    os.replace(tmp, self.path)
                finally:
                    tmp.unlink(missing_ok=True)
            finally:
                fcntl.flock(lock, fcntl.LOCK_UN)

    @contextlib.contextmanager
    def read(self) -> Iterator[h5py.File]:
        """Open the session read-only (a consistent snapshot, even while a writer commits)."""
        with h5py.File(self.path, "r") as f:
            yield f

    @property
    def info(self) -> dict[str, Any]:
        with self.read() as f:
            return attrs_dict(f)

    # ------------------------------------------------------------- recordings
    def recordings(self) -> list[dict[str, Any]]:
        """Every registered recording: its metadata dict with 'id' added, in registration order."""
        with self.read() as f:
            return [{"id": k, **attrs_dict(g)} for k, g in sorted(f["recordings"].items())]

    def recording(self, rec_id: str) -> dict[str, Any]:
        with self.read() as f:
            if rec_id not in f["recordings"]:
                known = ", ".join(sorted(f["recordings"])) or "none"
                raise SessionError(f"{self.path}: no recording {rec_id!r} (registered: {known})")
            return {"id": rec_id, **attrs_dict(f["recordings"][rec_id])}

    def find_recording(self, header_path: str | Path) -> str | None:
        """Id of the recording registered from this header file, or None."""
        key = str(Path(header_path).resolve())
        for r in self.recordings():
            if r.get("header_path_abs") == key:
                return r["id"]
        return None

    def export_path(self, rec: dict[str, Any]) -> Path:
        """Absolute path of a recording's header file (stored relative to the session when possible)."""
        p = Path(rec["header_path"])
        return p if p.is_absolute() else (self.path.parent / p)

    def add_recording(self, header_path: str | Path, metadata: dict[str, Any] | None = None,
                      copy_frames: bool = False, take_pending: bool = False) -> tuple[str, bool]:
        """Register a complete export. Returns (recording id, newly added).

        `metadata` keys substrate, alpha_deg, drop_index, protocol_step, leds and recorded_at get
        their own attributes; the rest goes to 'extra'. With `take_pending`, the oldest metadata
        queued by `expect()` is taken in the same transaction and overrides `metadata`.
        Idempotent: an export already registered (same header path and checksums) returns its id.
        A registered export whose files have changed since is an error (the record is kept).
        """
        from . import photron

        rec = photron.open(header_path)
        files = [Path(p) for p in rec.files]
        sums = {p.name: sha256_file(p) for p in files}
        existing = self.find_recording(header_path)
        if existing is not None:
            old = self.recording(existing)
            if old.get("sha256") != sums:
                raise SessionError(f"{header_path}: already registered as {existing}, but its files changed "
                                   "since (checksums differ); the recorded data was not replaced")
            return existing, False
        try:
            rel = os.path.relpath(Path(header_path).resolve(), self.path.parent.resolve())
        except ValueError:
            rel = str(Path(header_path).resolve())
        with self.transaction() as f:
            meta = dict(metadata or {})
            if take_pending:
                meta.update(self.pop_expected(f) or {})
            attrs = {
                "header_path": rel,
                "header_path_abs": str(Path(header_path).resolve()),
                "files": [p.name for p in files],
                "sizes": {p.name: p.stat().st_size for p in files},
                "sha256": sums,
                "header": rec.header.summary(),
                "registered_at": now_iso(),
                "substrate": str(meta.pop("substrate", "")),
                "alpha_deg": float(meta.pop("alpha_deg", float("nan"))),
                "drop_index": int(meta.pop("drop_index", -1)),
                "protocol_step": str(meta.pop("protocol_step", "")),
                "leds": meta.pop("leds", {}),
                "recorded_at": str(meta.pop("recorded_at", f"{rec.header.date} {rec.header.time}".strip())),
                "extra": meta,
            }
            n = len(f["recordings"])
            rec_id = f"rec_{n + 1:05d}"
            while rec_id in f["recordings"]:
                n += 1
                rec_id = f"rec_{n + 1:05d}"
            g = f["recordings"].create_group(rec_id)
            for k, v in attrs.items():
                g.attrs[k] = _to_attr(v)
            if copy_frames:
                ext = self._copy_frames(rec, rec_id)
                g["frames"] = h5py.ExternalLink(os.path.relpath(ext, self.path.parent), "/frames")
        return rec_id, True

    def _copy_frames(self, rec, rec_id: str) -> Path:
        folder = self.path.with_suffix(".frames")
        folder.mkdir(exist_ok=True)
        target = folder / f"{rec_id}.h5"
        tmp = target.with_name(target.name + ".part")
        with h5py.File(tmp, "w") as f:
            ds = f.create_dataset("frames", shape=(len(rec),) + rec.frame_shape, dtype=np.uint16,
                                  chunks=(1,) + rec.frame_shape, compression="lzf")
            for start, block in rec.iter_chunks():
                ds[start:start + len(block)] = block
        os.replace(tmp, target)
        return target

    # ------------------------------------------------------------- journal / pending
    def journal_append(self, event: dict[str, Any]) -> None:
        """Append one event (a JSON-able dict; a 'time' is added) to /journal."""
        with self.transaction() as f:
            _append_str(f, "journal", json.dumps({"time": now_iso(), **event}))

    def journal(self) -> list[dict[str, Any]]:
        with self.read() as f:
            return [json.loads(s) for s in f["journal"].asstr()[:]] if "journal" in f else []

    def expect(self, metadata: dict[str, Any]) -> None:
        """Queue metadata for the next export that arrives (used by the protocol runner)."""
        with self.transaction() as f:
            _append_str(f, "pending", json.dumps(metadata))

    def pop_expected(self, f: h5py.File) -> dict[str, Any] | None:
        """Within a transaction: take the oldest queued metadata, or None."""
        if "pending" not in f or f["pending"].shape[0] == 0:
            return None
        items = list(f["pending"].asstr()[:])
        first = json.loads(items.pop(0))
        del f["pending"]
        f.create_dataset("pending", data=np.array(items, dtype=object), maxshape=(None,), dtype=_STR,
                         chunks=(256,))
        return first

    # ------------------------------------------------------------- results
    def write_group(self, where: str, arrays: dict[str, Any], attrs: dict[str, Any] | None = None,
                    replace: bool = True) -> None:
        """Write a group of datasets and attributes (e.g. '/calibration/crosstalk') in one transaction.

        Provenance (time, labkit version) is added to the attributes.
        """
        with self.transaction() as f:
            if where in f:
                if not replace:
                    raise SessionError(f"{self.path}: {where} exists already")
                del f[where]
            g = f.require_group(where)
            for k, v in arrays.items():
                g.create_dataset(k, data=v)
            for k, v in {"written_at": now_iso(), "labkit_version": __version__, **(attrs or {})}.items():
                g.attrs[k] = _to_attr(v)

    def read_group(self, where: str) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        """Datasets and attributes of a group written by `write_group`."""
        with self.read() as f:
            if where not in f:
                raise SessionError(f"{self.path}: nothing stored at {where}")
            g = f[where]
            arrays = {k: v[()] for k, v in g.items() if isinstance(v, h5py.Dataset)}
            return arrays, attrs_dict(g)

    def append_rows(self, where: str, row: dict[str, float | int], attrs: dict[str, Any] | None = None) -> int:
        """Append one row of scalar metrics to the resizable datasets of group `where`.

        Returns the number of rows after the append. Used for per-frame reconstruction metrics so
        an interrupted run keeps every finished frame.
        """
        with self.transaction() as f:
            g = f.require_group(where)
            for k, v in (attrs or {}).items():
                g.attrs[k] = _to_attr(v)
            n = None
            for k, v in row.items():
                if k not in g:
                    g.create_dataset(k, shape=(0,), maxshape=(None,), dtype=np.asarray(v).dtype, chunks=(1024,))
                ds = g[k]
                ds.resize((ds.shape[0] + 1,))
                ds[-1] = v
                n = ds.shape[0]
            return n or 0
