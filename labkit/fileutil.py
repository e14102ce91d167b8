"""Crash-safe file writing and file digests, shared by every module that writes results.

    with atomic_path(target) as tmp:       # write `tmp` by any means: torch.save, h5py, cv2.imwrite, savefig
        torch.save(obj, tmp)               # -> `target` appears complete or not at all
    atomic_write_text(path, text)
    file_sha256(path)                      # hex SHA-256

The temporary file sits beside the target (same file system, so the rename is atomic), is
hidden (a dot name: folder watchers and shard globs skip it), keeps the target's extension
(writers that pick the format by extension still work) and carries the host name and process id
(several machines may write into one shared folder). It is flushed to disk (fsync) before the
rename and the folder after it, so a crash or power cut leaves the old file or the new one.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import socket
from pathlib import Path
from typing import Iterator


def _fsync_path(path: Path, directory: bool = False) -> None:
    fd = os.open(path, os.O_RDONLY | (getattr(os, "O_DIRECTORY", 0) if directory else 0))
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


@contextlib.contextmanager
def atomic_path(target: str | Path) -> Iterator[Path]:
    """A temporary path to write instead of `target`; renamed over it when the block ends without an
    exception (after fsync), removed otherwise."""
    target = Path(target)
    tmp = target.with_name(f".{socket.gethostname()}-{os.getpid()}.{target.name}")
    try:
        yield tmp
        _fsync_path(tmp)
        os.replace(tmp, target)
    finally:
        tmp.unlink(missing_ok=True)
    try:
        _fsync_path(target.parent, directory=True)
    except OSError:  # some file systems cannot fsync a folder; the rename itself is still atomic
        pass


def atomic_write_bytes(path: str | Path, data: bytes) -> None:
    """Write `data` to `path` atomically (see `atomic_path`)."""
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


def atomic_write_text(path: str | Path, text: str) -> None:
    """Write `text` (UTF-8) to `path` atomically (see `atomic_path`)."""
    with atomic_path(path) as tmp:
        tmp.write_text(text, encoding="utf-8")


def file_sha256(path: str | Path) -> str:
    """Hex SHA-256 of a file's contents."""
    with open(path, "rb") as f:
        return hashlib.file_digest(f, "sha256").hexdigest()
