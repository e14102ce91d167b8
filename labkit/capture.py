"""Capture sessions: register Photron exports in a session file as they appear.

`ingest(session, folder)` registers every complete export in a folder (offline, idempotent);
`watch(session, folder)` polls a camera's export folder and registers each export once it is
complete: header and frames present, the frames' size matching the header, and no file changed
for `settle_s` seconds. Each newly registered export takes the oldest metadata queued by the
protocol runner (`Session.expect`), else the defaults given.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

from .errors import LabkitError
from .io import photron
from .io.session import Session


def find_headers(folder: str | Path) -> list[Path]:
    """Photron headers (.cihx preferred over .cih of the same name) in a folder, sorted by name."""
    folder = Path(folder)
    if not folder.is_dir():
        raise LabkitError(f"{folder}: export folder not found")
    by_stem: dict[str, Path] = {}
    for p in sorted(folder.iterdir()):
        if p.suffix.lower() in (".cihx", ".cih") and not p.name.startswith("."):
            if p.stem not in by_stem or p.suffix.lower() == ".cihx":
                by_stem[p.stem] = p
    return [by_stem[k] for k in sorted(by_stem)]


def export_state(header: Path) -> tuple[bool, str, float]:
    """(complete, reason if not, newest modification time of its files)."""
    try:
        rec = photron.open(header)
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
