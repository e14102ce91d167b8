"""Crash-safe, in-place commits to an HDF5 file: a page journal under h5py, and the file's locks.

    with writer_lock(path, timeout_s=600):          # one writer at a time; says who holds it
        recover(path)                                # finish or drop what a killed writer left
        pf = PagedFile(path)
        with h5py.File(pf, "r+") as f:               # HDF5 writes land in memory pages
            ...
        pf.commit()                                  # journal, fsync, apply in place, fsync

    with reader_lock(path):                          # consistent reads, never during an apply
        with h5py.File(path, "r") as f: ...

Why: copying the whole file for every transaction makes a commit cost what the file weighs, and
a campaign's session grows to tens of thousands of frames. Here HDF5 runs on a Python file object
(h5py's "fileobj" driver) whose writes go to an overlay of 4 KiB pages; reads see the overlay over
the file. A commit writes the changed pages to a journal beside the file (`.NAME.journal`: the
pages, the new file size, a SHA-256 of it all and a commit marker) and fsyncs it: from then on
the transaction is durable. The pages are then written in place and fsynced, and the journal is
removed. A commit costs what it changes (a frame's row, contours and the B-tree nodes above
them), not what the file holds.

Crash safety: a writer killed before the journal's marker leaves the file untouched (the torn
journal is dropped); one killed after it has its commit replayed by the next labkit that opens
the file (`recover`, idempotent). Readers take a shared lock (`.NAME.rlock`) that the writer
takes exclusively only while it writes pages in place, so a reader never sees half a commit; a
reader that finds a live writer's journal waits for it to go first, so readers never starve it.
A plain h5py reader that bypasses labkit sees a consistent file except after a writer was killed
in the few milliseconds of an apply, until labkit opens the file once (`labkit session check`).

Space: HDF5 does not reuse all the space an in-place commit frees (a few kB per commit of a
frame, e.g. the global-heap collection of its text columns), and rewritten attributes are not
reused at all, so commits never rewrite an attribute whose value did not change, and `compact`
(`labkit session compact`) rewrites a file without its free space. HDF5's persistent free-space
manager was measured to reuse none of it, so new files do without it (CREATE_OPTIONS).
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import hashlib
import io
import json
import os
import socket
import struct
import sys
import time
from pathlib import Path
from typing import Iterator

from ..errors import SessionError

PAGE = 4096
#: how new session files are created (h5py.File keywords): HDF5's 1.10 file format, whose groups
#: keep many links in a fractal heap with a v2 B-tree and whose growing datasets are indexed by an
#: extensible array, so a commit into a run of 50,000 frames dirties about as many pages as one
#: into a run of 10 (measured: 43 ms against 88 ms per commit at 50,000 frames in the earliest
#: format; BENCHMARKS.md "Session store"); read by HDF5 >= 1.10 (h5py wheels since 2.10).
#: LABKIT_STORE_FSM=1 adds HDF5's persistent free-space manager (measured: it reuses none of what
#: in-place commits free, and its section list, rewritten at every close, grows with the file)
CREATE_OPTIONS: dict = ({"fs_strategy": "fsm", "fs_persist": True, "libver": ("v110", "latest")}
                        if os.environ.get("LABKIT_STORE_FSM") == "1" else {"libver": ("v110", "latest")})
_MAGIC = b"LKJOURN1"
_MARK = b"COMMITTED\n"
#: how long a writer waits for another writer, and a reader for a commit being applied, s
LOCK_TIMEOUT_S = float(os.environ.get("LABKIT_LOCK_TIMEOUT_S", "600"))
#: test hook: `os._exit(9)` after this many pages of an apply (a kill -9 in the middle of one)
_CRASH_AFTER_PAGES = int(os.environ.get("LABKIT_STORE_CRASH_AFTER_PAGES", "-1"))
#: test hook: `os._exit(9)` after writing this many bytes of the journal (a torn journal)
_CRASH_IN_JOURNAL = int(os.environ.get("LABKIT_STORE_CRASH_IN_JOURNAL", "-1"))


def journal_path(path: Path) -> Path:
    return path.with_name(f".{path.name}.journal")


def _lock_path(path: Path) -> Path:
    return path.with_name(f".{path.name}.lock")


def _rlock_path(path: Path) -> Path:
    return path.with_name(f".{path.name}.rlock")


class PagedFile(io.RawIOBase):
    """A file object over `path` whose writes go to in-memory 4 KiB pages (see the module docstring).

    Reads return the overlay where a page was written, the file's bytes elsewhere; the size is
    the larger of the file's and what was written (or what `truncate` set).
    """

    def __init__(self, path: str | Path):
        super().__init__()
        self.path = Path(path)
        self._fd = os.open(self.path, os.O_RDONLY)
        self._base_size = os.fstat(self._fd).st_size
        self.size = self._base_size
        self.pages: dict[int, bytearray] = {}
        self._pos = 0

    # -- io.RawIOBase
    def readable(self) -> bool:
        return True

    def writable(self) -> bool:
        return True

    def seekable(self) -> bool:
        return True

    def seek(self, offset: int, whence: int = 0) -> int:
        base = {0: 0, 1: self._pos, 2: self.size}[whence]
        self._pos = base + offset
        return self._pos

    def tell(self) -> int:
        return self._pos

    def _base(self, offset: int, n: int) -> bytes:
        """`n` bytes of the underlying file at `offset` (zeros past its end or past `size`)."""
        end = min(offset + n, self._base_size, self.size)
        got = os.pread(self._fd, end - offset, offset) if end > offset else b""
        return got + bytes(n - len(got))

    def _page(self, k: int) -> bytearray:
        p = self.pages.get(k)
        if p is None:
            p = self.pages[k] = bytearray(self._base(k * PAGE, PAGE))
        return p

    def readinto(self, buf) -> int:
        m = memoryview(buf).cast("B")
        n = max(0, min(len(m), self.size - self._pos))
        done, pos = 0, self._pos
        while done < n:
            k, off = divmod(pos, PAGE)
            if k in self.pages:
                take = min(PAGE - off, n - done)
                m[done:done + take] = self.pages[k][off:off + take]
            else:  # a run of pages not in the overlay: one read
                j = k + 1
                while j * PAGE < pos + (n - done) and j not in self.pages:
                    j += 1
                take = min(j * PAGE - pos, n - done)
                m[done:done + take] = self._base(pos, take)
            done += take
            pos += take
        self._pos = pos
        return n

    def write(self, data) -> int:
        m = memoryview(data).cast("B")
        pos, done = self._pos, 0
        while done < len(m):
            k, off = divmod(pos, PAGE)
            take = min(PAGE - off, len(m) - done)
            self._page(k)[off:off + take] = m[done:done + take]
            done += take
            pos += take
        self._pos = pos
        self.size = max(self.size, pos)
        return len(m)

    def truncate(self, size: int | None = None) -> int:
        size = self._pos if size is None else int(size)
        if size < self.size:
            for k in [k for k in self.pages if k * PAGE >= size]:
                del self.pages[k]
            k, off = divmod(size, PAGE)
            if off and k in self.pages:
                self.pages[k][off:] = bytes(PAGE - off)
            self._base_size = min(self._base_size, size)
        self.size = size
        return size

    def flush(self) -> None:
        pass

    def close(self) -> None:
        if not self.closed:
            os.close(self._fd)
        super().close()

    # -- commit
    @property
    def changed_bytes(self) -> int:
        return len(self.pages) * PAGE

    def commit(self, lock_timeout_s: float | None = None) -> int:
        """Make the overlay durable and apply it (module docstring); returns the pages written."""
        if not self.pages and self.size == self._base_size:
            return 0
        pages = sorted(self.pages.items())
        jp = journal_path(self.path)
        _write_journal(jp, self.size, pages)
        with reader_lock(self.path, exclusive=True, timeout_s=lock_timeout_s):
            _apply(self.path, self.size, pages)
            jp.unlink()  # not fsynced: a journal that reappears after a crash is replayed again, harmlessly
        return len(pages)


def _write_journal(jp: Path, size: int, pages: list[tuple[int, bytearray]]) -> None:
    head = _MAGIC + struct.pack("<QQQ", PAGE, size, len(pages))
    h = hashlib.sha256(head)
    written = 0
    fd = os.open(jp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
    try:
        os.write(fd, head)
        written += len(head)
        for k, data in pages:
            rec = struct.pack("<Q", k) + bytes(data)
            h.update(rec)
            if 0 <= _CRASH_IN_JOURNAL <= written + len(rec):
                os.write(fd, rec[:max(0, _CRASH_IN_JOURNAL - written)])
                os._exit(9)
            os.write(fd, rec)
            written += len(rec)
        os.write(fd, h.digest() + _MARK)
        os.fsync(fd)
    finally:
        os.close(fd)
    _fsync_dir(jp.parent)


def _read_journal(jp: Path) -> tuple[int, list[tuple[int, bytes]]] | None:
    """(new size, pages) of a complete journal; None for a torn or foreign one."""
    raw = jp.read_bytes()
    head_n = len(_MAGIC) + 24
    if len(raw) < head_n + 32 + len(_MARK) or not raw.startswith(_MAGIC) or not raw.endswith(_MARK):
        return None
    page, size, n = struct.unpack("<QQQ", raw[len(_MAGIC):head_n])
    body_end = head_n + n * (8 + page)
    if page != PAGE or body_end + 32 + len(_MARK) != len(raw):
        return None
    if hashlib.sha256(raw[:body_end]).digest() != raw[body_end:body_end + 32]:
        return None
    pages = []
    for i in range(n):
        at = head_n + i * (8 + page)
        (k,) = struct.unpack("<Q", raw[at:at + 8])
        pages.append((k, raw[at + 8:at + 8 + page]))
    return size, pages


def _apply(path: Path, size: int, pages) -> None:
    fd = os.open(path, os.O_WRONLY)
    try:
        for i, (k, data) in enumerate(pages):
            if i == _CRASH_AFTER_PAGES:
                os._exit(9)
            os.pwrite(fd, bytes(data), k * PAGE)
        os.ftruncate(fd, size)
        os.fsync(fd)
    finally:
        os.close(fd)


def _fsync_dir(folder: Path) -> None:
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def recover(path: Path) -> str:
    """With the writer lock held: replay a complete journal a killed writer left, or drop a torn
    one. Returns "replayed", "dropped" or "" (nothing to do)."""
    jp = journal_path(path)
    if not jp.exists():
        return ""
    got = _read_journal(jp)
    if got is None:
        jp.unlink()
        _fsync_dir(path.parent)
        return "dropped"
    with reader_lock(path, exclusive=True):
        _apply(path, *got)
        jp.unlink()
        _fsync_dir(path.parent)
    return "replayed"


# ------------------------------------------------------------------ locks
def _holder(lock_file: Path) -> str:
    try:
        info = json.loads(lock_file.read_text() or "{}")
    except (OSError, ValueError):
        return "another process"
    if not info:
        return "another process"
    return (f"pid {info.get('pid')} on {info.get('host')} ({info.get('command', '?')}, since "
            f"{info.get('since', '?')})")


def _flock(fh, mode: int, timeout_s: float, what: str, lock_file: Path,
           hint: str = "wait for it to finish, or stop it (set LABKIT_LOCK_TIMEOUT_S to wait longer)") -> None:
    deadline = time.monotonic() + timeout_s
    delay = 0.005
    while True:
        try:
            fcntl.flock(fh, mode | fcntl.LOCK_NB)
            return
        except OSError as exc:
            if exc.errno not in (errno.EAGAIN, errno.EACCES, errno.EWOULDBLOCK):
                raise
        if time.monotonic() >= deadline:
            held = f"still locked after {timeout_s:g} s by" if timeout_s > 0 else "held by"
            raise SessionError(f"{what}: {held} {_holder(lock_file)}; {hint}")
        time.sleep(delay)
        delay = min(delay * 2, 0.2)


@contextlib.contextmanager
def writer_lock(path: Path, timeout_s: float | None = None) -> Iterator[None]:
    """The one-writer lock of `path`; its file names the holder (pid, host, command, since)."""
    with _named_lock(_lock_path(path), LOCK_TIMEOUT_S if timeout_s is None else timeout_s,
                     f"{path}: another labkit is writing it"):
        yield


@contextlib.contextmanager
def claim(path: Path, purpose: str, timeout_s: float = 0.0) -> Iterator[None]:
    """Hold `path` for one long job (e.g. "reprocess") so that a second job of the same purpose
    on it is refused at once (SessionError naming the holder) instead of redoing the same work.
    Independent of the writer lock: the holder still commits through transactions."""
    lp = Path(path).with_name(f".{Path(path).name}.{purpose}.lock")
    with _named_lock(lp, timeout_s, f"{path}: another labkit runs {purpose} on it",
                     "wait for it to finish (its work is not done twice), or stop it"):
        yield


@contextlib.contextmanager
def _named_lock(lp: Path, timeout_s: float, what: str, hint: str | None = None) -> Iterator[None]:
    with open(lp, "a+") as fh:
        _flock(fh, fcntl.LOCK_EX, timeout_s, what, lp, *([hint] if hint else []))
        try:
            fh.seek(0)
            fh.truncate()
            from .session import now_iso

            fh.write(json.dumps({"pid": os.getpid(), "host": socket.gethostname(),
                                 "command": " ".join(sys.argv[:3])[:120], "since": now_iso()}))
            fh.flush()
            yield
        finally:
            fh.seek(0)
            fh.truncate()
            fh.flush()
            fcntl.flock(fh, fcntl.LOCK_UN)


def writer_alive(path: Path) -> bool:
    """Whether a process holds `path`'s writer lock now."""
    lp = _lock_path(path)
    if not lp.exists():
        return False
    with open(lp, "a+") as fh:
        try:
            fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            return True
        fcntl.flock(fh, fcntl.LOCK_UN)
        return False


@contextlib.contextmanager
def reader_lock(path: Path, exclusive: bool = False, timeout_s: float | None = None) -> Iterator[None]:
    """Shared while reading, exclusive while a commit is applied in place."""
    rp = _rlock_path(path)
    try:
        fh = open(rp, "a+")
    except OSError:  # a read-only folder: no writer can be applying there either
        yield
        return
    with fh:
        what = f"{path}: a commit is being applied" if not exclusive else f"{path}: readers hold it"
        _flock(fh, fcntl.LOCK_EX if exclusive else fcntl.LOCK_SH,
               LOCK_TIMEOUT_S if timeout_s is None else timeout_s, what, rp if exclusive else _lock_path(path))
        try:
            yield
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)


def ensure_recovered(path: Path, timeout_s: float | None = None) -> str:
    """Before reading: wait while a live writer applies a commit (its journal exists), so that a
    stream of readers never starves it; if a killed writer left a journal, replay or drop it.
    Returns what `recover` did ("" when nothing was left)."""
    jp = journal_path(path)
    deadline = time.monotonic() + (LOCK_TIMEOUT_S if timeout_s is None else timeout_s)
    delay = 0.002
    while jp.exists():
        if not writer_alive(path):
            try:
                with writer_lock(path, timeout_s=LOCK_TIMEOUT_S):
                    return recover(path)
            except OSError:  # read-only folder: the file is read as it is
                return ""
        if time.monotonic() > deadline:
            raise SessionError(f"{path}: a commit has been applied for longer than the lock timeout by "
                               f"{_holder(_lock_path(path))}")
        time.sleep(delay)
        delay = min(delay * 2, 0.05)
    return ""


def compact(path: Path) -> tuple[int, int]:
    """Rewrite `path` without free space (every object and attribute copied); atomic. Returns the
    (bytes before, bytes after). Call with the writer lock held."""
    import h5py

    from ..fileutil import atomic_path

    before = path.stat().st_size
    with atomic_path(path) as tmp:
        with h5py.File(path, "r") as src, h5py.File(tmp, "w", **CREATE_OPTIONS) as dst:
            for k, v in src.attrs.items():
                dst.attrs[k] = v
            for name in src:
                link = src.get(name, getlink=True)
                if isinstance(link, h5py.ExternalLink):
                    dst[name] = h5py.ExternalLink(link.filename, link.path)
                else:
                    src.copy(src[name], dst, name=name, expand_external=False, expand_soft=False)
    return before, path.stat().st_size
