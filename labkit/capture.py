"""Capture sessions: register recordings (any format labkit reads) in a session file as they appear.

`ingest(session, folder)` registers every complete export in a folder (offline, idempotent);
`watch(session, folder)` polls a camera's export folder and registers each export once it is
complete: header and frames present, the frames' size matching the header, and no file changed
for `settle_s` seconds. Each newly registered export takes the oldest metadata queued by
`Session.expect`, else the defaults given.

`await_export(...)` is what the protocol runner uses for one drop: it registers the first
complete export that appeared after that drop's trigger and fits the armed camera settings
(size, frame rate, frame count), with the drop's own metadata in the same transaction (so the
registration is also the drop's "done" mark); anything else in the folder is reported and left
alone. No queue is involved, so metadata of an interrupted drop cannot reach another export.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

from .errors import LabkitError
from .io import recording
from .io.session import Session


def find_headers(folder: str | Path) -> list[Path]:
    """The recordings in a camera's export folder, of every registered format, sorted by name:
    Photron headers (.cihx preferred over .cih of the same name), TIFF stacks, image folders
    (`labkit.io.recording.find`)."""
    folder = Path(folder)
    if not folder.is_dir():
        raise LabkitError(f"{folder}: export folder not found")
    return recording.find(folder)


def export_state(header: Path) -> tuple[bool, str, float]:
    """(complete, reason if not, newest modification time of its files)."""
    try:
        rec = recording.open(header)
    except LabkitError as exc:
        return False, str(exc), time.time()
    mtime = max(p.stat().st_mtime for p in rec.files)
    return True, "", mtime


@dataclass
class IngestReport:
    added: list[str] = field(default_factory=list)
    known: list[str] = field(default_factory=list)
    incomplete: dict[str, str] = field(default_factory=dict)


def register(session: Session, header: Path, defaults: dict[str, Any] | None = None,
             copy_frames: bool = False) -> tuple[str, bool]:
    """Register one export, attaching the oldest queued metadata over `defaults`."""
    return session.add_recording(header, defaults, copy_frames=copy_frames, take_pending=True)


def ingest(session: Session, folder: str | Path, defaults: dict[str, Any] | None = None,
           copy_frames: bool = False, progress: Callable[[int, int], None] | None = None) -> IngestReport:
    """Register every complete export in `folder`; re-ingesting the same folder adds nothing."""
    report = IngestReport()
    headers = find_headers(folder)
    for k, h in enumerate(headers):
        ok, why, _ = export_state(h)
        if not ok:
            report.incomplete[h.name] = why
        else:
            rec_id, new = register(session, h, defaults, copy_frames)
            (report.added if new else report.known).append(rec_id)
        if progress:
            progress(k + 1, len(headers))
    return report


def watch(session: Session, folder: str | Path, defaults: dict[str, Any] | None = None,
          poll_s: float = 0.5, settle_s: float = 1.0, timeout_s: float | None = None,
          max_exports: int | None = None, on_added: Callable[[str, Path], None] | None = None,
          stop: Callable[[], bool] | None = None) -> list[str]:
    """Poll `folder` and register each export once complete and unchanged for `settle_s` seconds.

    Stops after `timeout_s` seconds, after `max_exports` new registrations, or when `stop()`
    returns True. Returns the ids registered.
    """
    t0 = time.monotonic()
    added: list[str] = []
    known = {str(session.export_path(r).resolve()) for r in session.recordings()}
    while True:
        chosen = None  # the first fitting export; the scan goes on so that every other one is reported
        for h in find_headers(folder):
            key = str(h.resolve())
            if key in known:
                continue  # registered earlier: no need to hash it again
            ok, _, mtime = export_state(h)
            if not ok or time.time() - mtime < settle_s:
                continue
            rec_id, new = register(session, h, defaults)
            known.add(key)
            if new:
                added.append(rec_id)
                if on_added:
                    on_added(rec_id, h)
            if max_exports is not None and len(added) >= max_exports:
                return added
        if stop and stop():
            return added
        if timeout_s is not None and time.monotonic() - t0 > timeout_s:
            return added
        time.sleep(poll_s)


@dataclass
class Armed:
    """The camera settings an export must fit: pixels, frames per second, frames (None: not checked)."""

    width: int
    height: int
    fps: float
    frames: int | None = None

    def mismatch(self, header) -> str:
        """Why an export's header does not fit these settings ('' if it fits)."""
        why = []
        if (header.width, header.height) != (self.width, self.height):
            why.append(f"{header.width}x{header.height} px, armed {self.width}x{self.height}")
        if abs(float(header.fps) - self.fps) > 1e-6 * self.fps:
            why.append(f"{header.fps:g} fps, armed {self.fps:g}")
        if self.frames is not None and int(header.frames) != self.frames:
            why.append(f"{header.frames} frames, armed {self.frames}")
        return "; ".join(why)


def await_export(session: Session, folder: str | Path, armed: Armed | None, after_t: float,
                 metadata: dict[str, Any], settle_s: float = 0.3, timeout_s: float = 60.0, poll_s: float = 0.05,
                 on_ignored: Callable[[Path, str], None] | None = None, ignored: set | None = None,
                 known: set | None = None) -> str | None:
    """Register the first export for one trigger; returns its recording id, or None on timeout.

    Accepted: complete, unchanged for `settle_s`, every file written at or after `after_t`
    (time.time() of the trigger) and fitting `armed`. Every other unregistered export is passed
    once to `on_ignored(header, reason)` (remembered in `ignored`) and left alone. `known`: the
    resolved header paths already registered (read from the session if not given; updated).
    """
    t0 = time.monotonic()
    ignored = set() if ignored is None else ignored
    if known is None:
        known = {str(session.export_path(r).resolve()) for r in session.recordings()}
    while True:
        chosen = None  # the first fitting export; the scan goes on so that every other one is reported
        for h in find_headers(folder):
            key = str(h.resolve())
            if key in known or key in ignored:
                continue
            ok, why, mtime = export_state(h)
            if not ok:
                continue  # still being written (or broken: reported once it stays so)
            try:
                rec = recording.open(h)
                first = min(p.stat().st_mtime for p in rec.files)
            except (LabkitError, OSError) as exc:
                ignored.add(key)
                on_ignored and on_ignored(h, str(exc))
                continue
            if first < after_t - 0.05:
                ignored.add(key)
                on_ignored and on_ignored(h, "written before this drop's trigger (stale)")
                continue
            bad = armed.mismatch(rec.header) if armed else ""
            if bad:
                ignored.add(key)
                on_ignored and on_ignored(h, f"does not fit the armed camera ({bad})")
                continue
            if time.time() - mtime < settle_s:
                continue
            if chosen is None:
                chosen = (h, key)
        if chosen is not None:
            rec_id, _ = session.add_recording(chosen[0], metadata)
            known.add(chosen[1])
            return rec_id
        if time.monotonic() - t0 > timeout_s:
            return None
        time.sleep(poll_s)


def unregistered(session: Session, folder: str | Path) -> list[Path]:
    """Headers in `folder` that no recording of the session points to."""
    known = {str(session.export_path(r).resolve()) for r in session.recordings()}
    try:
        return [h for h in find_headers(folder) if str(h.resolve()) not in known]
    except LabkitError:
        return []
