"""Safe use of names and files that come from users: path-safe names, bounded reads, printable text.

- `safe_name(text)` turns a name from a protocol, rig or session (which may hold `../`, `/`, NUL or
  control characters) into one file-name component that cannot leave its folder.
- `read_regular_file(path, limit_bytes)` reads a file only if it is a regular file (no FIFO, device
  or folder, which would hang or fail) and not larger than the limit.
- `printable(text)` escapes control characters (ESC, NUL, ...) so header text cannot drive a terminal.
- `check_path_length(path, what)` refuses a path the operating system cannot take (a component over
  NAME_MAX bytes, the whole over PATH_MAX) with one clear error, before any work is done on it;
  `reserve` leaves room for the hidden temporary name an atomic write adds beside the target.
"""

from __future__ import annotations

import os
import re
import stat
import unicodedata
from pathlib import Path

from .errors import LabkitError

#: Characters kept in a file-name component; everything else becomes "_".
_UNSAFE = re.compile(r"[^A-Za-z0-9._+-]+")
#: Bytes one file-name component and one whole path may have (Linux's NAME_MAX and PATH_MAX).
NAME_MAX = 255
PATH_MAX = 4096
#: C0 and C1 control characters and DEL (tab and newline are handled by the callers that allow them).
_CONTROL = re.compile(r"[\x00-\x1f\x7f-\x9f]")


def safe_name(text: str, default: str = "unnamed", max_len: int = 100) -> str:
    """One file-name component made from `text`: ASCII letters, digits and `._+-` only.

    Runs of other characters (spaces, `/`, `\\`, NUL, control characters, non-ASCII) become one
    `_`; leading dots are removed so the result is never `.`, `..` or hidden; the result is cut to
    `max_len` characters and falls back to `default` when nothing is left.

    >>> safe_name("PDMS orientation campaign")
    'PDMS_orientation_campaign'
    >>> safe_name("../../..")
    'unnamed'
    >>> safe_name("../../../tmp/x")
    'tmp_x'
    """
    ascii_text = unicodedata.normalize("NFKD", str(text)).encode("ascii", "ignore").decode("ascii")
    # leading dots and underscores both go: "../x" becomes "_.._x" -> "x", never ".._x" (hidden)
    name = _UNSAFE.sub("_", ascii_text).lstrip("._")
    name = name[:max_len].lstrip("._").rstrip("_")
    if not name or set(name) <= {".", "_"}:
        return default
    return name


def check_path_length(path: str | Path, what: str = "path", error: type[LabkitError] = LabkitError,
                      reserve: int = 0) -> Path:
    """`path` if the operating system can take it, else `error` naming it (shortened) and the limit.

    Each component may have at most NAME_MAX bytes (the last one `reserve` fewer: room for a
    temporary name written beside it), the whole path at most PATH_MAX bytes (as absolute path).
    """
    path = Path(path)
    shown = str(path) if len(str(path)) <= 80 else f"{str(path)[:40]}...{str(path)[-20:]}"
    try:
        full = os.fsencode(os.path.abspath(path))
    except (ValueError, UnicodeError) as exc:
        raise error(f"{shown}: not a usable {what} ({exc})") from None
    if b"\x00" in full:
        raise error(f"{shown}: a {what} cannot hold a NUL character")
    if len(full) >= PATH_MAX:
        raise error(f"{shown}: {what} is {len(full)} bytes long; paths may have at most {PATH_MAX - 1}")
    parts = path.parts
    for k, part in enumerate(parts):
        limit = NAME_MAX - (reserve if k == len(parts) - 1 else 0)
        size = len(os.fsencode(part))
        if size > limit:
            extra = f" (less {reserve} for the temporary name written beside it)" if k == len(parts) - 1 and reserve else ""
            raise error(f"{shown}: {what} has a name of {size} bytes ({part[:24]}...); file names may have at "
                        f"most {NAME_MAX} bytes{extra}")
    return path


def printable(text: str) -> str:
    """`text` with every control character written as a visible escape (`\\x1b`), newline and tab too."""
    return _CONTROL.sub(lambda m: f"\\x{ord(m.group()):02x}", text)


def control_characters(text: str, allow: str = "") -> list[str]:
    """The distinct control characters in `text` (escaped, e.g. `\\x00`), except those in `allow`."""
    found = sorted({c for c in _CONTROL.findall(text) if c not in allow})
    return [f"\\x{ord(c):02x}" for c in found]


def read_regular_file(path: str | Path, limit_bytes: int, what: str = "file",
                      error: type[LabkitError] = LabkitError) -> bytes:
    """The bytes of `path`, refusing anything that is not a regular file of at most `limit_bytes`.

    A FIFO, socket or character device (e.g. `/dev/urandom`) would block or never end; a folder
    cannot be read. Every refusal is an `error` (a LabkitError subclass) naming the path.
    """
    path = Path(path)
    try:
        st = os.stat(path)
    except FileNotFoundError:
        raise error(f"{path}: {what} not found") from None
    except OSError as exc:
        raise error(f"{path}: cannot read {what} ({exc.strerror})") from None
    if stat.S_ISDIR(st.st_mode):
        raise error(f"{path}: is a folder, expected a {what}")
    if not stat.S_ISREG(st.st_mode):
        raise error(f"{path}: is not a regular file (a pipe or device?), expected a {what}")
    if st.st_size > limit_bytes:
        raise error(f"{path}: {what} is {st.st_size} bytes, more than the {limit_bytes} a {what} may have")
    try:
        # O_NONBLOCK: should the path have been swapped for a FIFO since the stat, open does not block
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0))
    except OSError as exc:
        raise error(f"{path}: cannot read {what} ({exc.strerror})") from None
    with os.fdopen(fd, "rb") as f:
        if not stat.S_ISREG(os.fstat(f.fileno()).st_mode):
            raise error(f"{path}: is not a regular file, expected a {what}")
        raw = f.read(limit_bytes + 1)
    if len(raw) > limit_bytes:
        raise error(f"{path}: {what} is larger than the {limit_bytes} bytes a {what} may have")
    return raw
