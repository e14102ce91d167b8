"""Crash-safe file writing and file digests, shared by every module that writes results.

    with atomic_path(target) as tmp:       # write `tmp` by any means: torch.save, h5py, cv2.imwrite, savefig
        torch.save(obj, tmp)               # -> `target` appears complete or not at all
    atomic_write_text(path, text)
    file_sha256(path)                      # hex SHA-256
    check_output_path(path, "HTML page")   # before any work: refuse what atomic_path would refuse

The temporary file sits beside the target (same file system, so the rename is atomic), is
hidden (a dot name: folder watchers and shard globs skip it), keeps the target's extension
(writers that pick the format by extension still work) and carries the host name and process id
(several machines may write into one shared folder). It is flushed to disk (fsync) before the
rename and the folder after it, so a crash or power cut leaves the old file or the new one.

Only regular files are replaced, or new paths created: a target that is a symbolic link, a device
(`/dev/full`), a FIFO, a socket or a folder is refused by name (the rename would otherwise swap the
device node or the link itself for the file). A name too long for the file system, once the
temporary prefix is added, is refused before anything is written.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import socket
import stat
from pathlib import Path
from typing import Iterator

from .errors import LabkitError
from .paths import check_path_length


class OutputPathError(LabkitError):
    """An output path labkit will not write: not a regular file, or a name the file system cannot take."""


def _tmp_name(target: Path) -> Path:
    return target.with_name(f".{socket.gethostname()}-{os.getpid()}.{target.name}")


def check_output_path(target: str | Path, what: str = "output file") -> Path:
    """`target` as a Path if labkit may write it (a regular file or a new path), else OutputPathError.

    Refused, by name: a symbolic link (even to a regular file), a device, FIFO, socket or folder,
    and a name that would exceed the file system's limit once the temporary prefix is added.
    """
    target = Path(target)
    reserve = len(os.fsencode(_tmp_name(target).name)) - len(os.fsencode(target.name))
    check_path_length(target, what, OutputPathError, reserve=reserve)
    try:
        st = os.lstat(target)
    except FileNotFoundError:
        return target
    except OSError as exc:
        raise OutputPathError(f"{target}: cannot write the {what} ({exc.strerror})") from None
    kind = ("a symbolic link" if stat.S_ISLNK(st.st_mode) else "a folder" if stat.S_ISDIR(st.st_mode)
            else "a device" if stat.S_ISCHR(st.st_mode) or stat.S_ISBLK(st.st_mode)
            else "a FIFO (named pipe)" if stat.S_ISFIFO(st.st_mode) else "a socket" if stat.S_ISSOCK(st.st_mode)
            else None)
    if kind:
        raise OutputPathError(f"{target}: is {kind}; the {what} is written only as a regular file or a new path")
    return target


def _fsync_path(path: Path, directory: bool = False) -> None:
    fd = os.open(path, os.O_RDONLY | (getattr(os, "O_DIRECTORY", 0) if directory else 0))
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def check_output_folder(folder: str | Path, what: str = "output folder") -> Path:
    """`folder` as a Path if it is a folder or a new path the file system can take, else OutputPathError."""
    folder = Path(folder)
    check_path_length(folder / "x", what, OutputPathError, reserve=0)
    if folder.exists() and not folder.is_dir():
        raise OutputPathError(f"{folder}: the {what} is a file (or device), expected a folder or a new path")
    return folder


@contextlib.contextmanager
def atomic_path(target: str | Path) -> Iterator[Path]:
    """A temporary path to write instead of `target`; renamed over it when the block ends without an
    exception (after fsync), removed otherwise. `target` must pass `check_output_path`."""
    target = check_output_path(target)
    tmp = _tmp_name(target)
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
